// Renders the job form (method, preset, per-method options) from a GET /api/v1/options document.
import type { JobCreate, MethodOptions, Option, Options } from "../api/client";
import { clear, h } from "./dom";

export interface OptionsForm {
  element: HTMLElement;
  method(): string;
  setMethod(name: string): void;
  /** The job to create: only options that differ from their defaults are sent. Throws on invalid input. */
  value(): JobCreate;
}

let uid = 0;

const TYPE_ALIASES: Record<string, Option["type"]> = { integer: "int", number: "float", boolean: "bool", str: "string", enum: "choice" };

/** The option with its type normalised (the server may say integer/number/boolean, JSON-Schema style). */
export function normaliseOption(opt: Option): Option {
  const t = TYPE_ALIASES[opt.type as string] ?? opt.type;
  return t === opt.type ? opt : { ...opt, type: t };
}

/** Options rendered as fields: `preset` has its own selector. */
export function formOptions(m: MethodOptions): Option[] {
  return m.options.filter((o) => o.name !== "preset" && o.name !== "method").map(normaliseOption);
}

function optionInput(opt: Option, id: string): HTMLElement {
  const common = { id, name: opt.name, "data-option": opt.name, "data-type": opt.type };
  switch (opt.type) {
    case "bool":
      return h("input", { ...common, type: "checkbox", checked: opt.default === true });
    case "choice": {
      const sel = h("select", common);
      for (const c of opt.choices ?? []) sel.appendChild(h("option", { value: c }, c));
      if (typeof opt.default === "string") sel.value = opt.default;
      return sel;
    }
    case "int":
    case "float":
      return h("input", {
        ...common,
        type: "number",
        step: opt.type === "int" ? 1 : "any",
        min: opt.min ?? undefined,
        max: opt.max ?? undefined,
        value: opt.default === null || opt.default === undefined ? "" : String(opt.default),
        inputmode: opt.type === "int" ? "numeric" : "decimal",
      });
    default:
      return h("input", { ...common, type: "text", value: opt.default === null || opt.default === undefined ? "" : String(opt.default) });
  }
}

export function readOption(opt: Option, el: HTMLInputElement | HTMLSelectElement): { value: unknown; error?: string } {
  if (opt.type === "bool") return { value: (el as HTMLInputElement).checked };
  const raw = el.value.trim();
  if (opt.type === "int" || opt.type === "float") {
    if (raw === "") return { value: opt.default ?? null };
    const v = Number(raw);
    if (!Number.isFinite(v)) return { value: raw, error: `${opt.name}: not a number` };
    if (opt.type === "int" && !Number.isInteger(v)) return { value: v, error: `${opt.name}: must be a whole number` };
    if (opt.min !== null && opt.min !== undefined && v < opt.min) return { value: v, error: `${opt.name}: at least ${opt.min}` };
    if (opt.max !== null && opt.max !== undefined && v > opt.max) return { value: v, error: `${opt.name}: at most ${opt.max}` };
    return { value: v };
  }
  if (opt.type === "choice" && opt.choices && !opt.choices.includes(raw)) return { value: raw, error: `${opt.name}: not one of ${opt.choices.join(", ")}` };
  return { value: raw };
}

export function renderOptionsForm(doc: Options, initialMethod?: string): OptionsForm {
  const id = ++uid;
  const methods = doc.methods ?? [];
  const methodSel = h("select", { id: `pf-method-${id}`, name: "method", "data-testid": "method" });
  for (const m of methods) methodSel.appendChild(h("option", { value: m.method }, m.method));
  const presetSel = h("select", { id: `pf-preset-${id}`, name: "preset", "data-testid": "preset" });
  const presetHelp = h("p", { class: "help", id: `pf-preset-help-${id}` });
  const optsBox = h("div", { class: "option-grid" });
  const details = h("details", { class: "advanced" }, h("summary", {}, "Advanced options"), optsBox);
  const element = h(
    "fieldset",
    { class: "options-form" },
    h("legend", {}, "Job"),
    h("div", { class: "row" },
      h("label", { for: methodSel.id }, "Method", methodSel),
      h("label", { for: presetSel.id }, "Preset", presetSel)),
    presetHelp,
    details,
  );

  let current: MethodOptions | undefined;

  const showPresetHelp = () => {
    const p = current?.presets.find((x) => x.name === presetSel.value);
    presetHelp.textContent = p?.help ?? "";
  };

  const setMethod = (name: string) => {
    current = methods.find((m) => m.method === name) ?? methods[0];
    if (!current) return;
    methodSel.value = current.method;
    clear(presetSel);
    for (const p of current.presets) presetSel.appendChild(h("option", { value: p.name ?? "" }, p.name ?? ""));
    const def = current.presets.find((p) => p.name === "balanced") ?? current.presets[0];
    if (def?.name) presetSel.value = def.name;
    showPresetHelp();
    clear(optsBox);
    for (const opt of formOptions(current)) {
      const inputId = `pf-opt-${id}-${opt.name}`;
      const input = optionInput(opt, inputId);
      const range = opt.min !== null && opt.min !== undefined || opt.max !== null && opt.max !== undefined
        ? ` (${opt.min ?? "…"}–${opt.max ?? "…"})` : "";
      const label = h("label", { for: inputId, class: opt.type === "bool" ? "check" : "" }, `${opt.name}${range}`);
      optsBox.appendChild(
        h("div", { class: "option" }, opt.type === "bool" ? [input, label] : [label, input], opt.help ? h("small", {}, opt.help) : null),
      );
    }
    details.hidden = formOptions(current).length === 0;
  };

  methodSel.addEventListener("change", () => setMethod(methodSel.value));
  presetSel.addEventListener("change", showPresetHelp);
  setMethod(initialMethod && methods.some((m) => m.method === initialMethod) ? initialMethod : (methods[0]?.method ?? ""));

  return {
    element,
    method: () => methodSel.value,
    setMethod,
    value(): JobCreate {
      if (!current) throw new Error("no methods offered by the server");
      const options: Record<string, unknown> = {};
      const errors: string[] = [];
      for (const opt of formOptions(current)) {
        const el = Array.from(optsBox.querySelectorAll<HTMLInputElement | HTMLSelectElement>("[data-option]")).find(
          (e) => e.dataset.option === opt.name,
        );
        if (!el) continue;
        const { value, error } = readOption(opt, el);
        if (error) errors.push(error);
        else if (value !== (opt.default ?? null) && !(value === "" && (opt.default === undefined || opt.default === null))) options[opt.name] = value;
      }
      if (errors.length) throw new Error(errors.join("; "));
      const job: JobCreate = { method: current.method as JobCreate["method"], preset: presetSel.value };
      if (Object.keys(options).length) job.options = options;
      return job;
    },
  };
}
