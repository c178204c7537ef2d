// @vitest-environment happy-dom
import { describe, expect, it } from "vitest";
import type { Option, Options } from "../api/client";
import { renderOptionsForm } from "./optionsForm";

const doc: Options = {
  methods: [
    { method: "sfm", presets: [{ name: "balanced", help: "default" }], options: [] },
    {
      method: "gaussians",
      presets: [{ name: "preview", help: "seconds to a first look" }, { name: "balanced", help: "the default" }, { name: "quality" }],
      options: [
        { name: "iterations", type: "int", default: 3000, min: 100, max: 100000, help: "steps" },
        { name: "lr", type: "float", default: 0.01, min: 0, max: 1 },
        { name: "sh_degree", type: "choice", default: "3", choices: ["0", "1", "2", "3"] },
        { name: "white_background", type: "bool", default: false },
        { name: "note", type: "string", default: "" },
      ],
    },
  ],
};

describe("renderOptionsForm", () => {
  it("renders methods, presets and one control per option with its default", () => {
    const f = renderOptionsForm(doc, "gaussians");
    const el = f.element;
    const methods = [...el.querySelectorAll<HTMLOptionElement>("select[name=method] option")].map((o) => o.value);
    expect(methods).toEqual(["sfm", "gaussians"]);
    const presets = [...el.querySelectorAll<HTMLOptionElement>("select[name=preset] option")].map((o) => o.value);
    expect(presets).toEqual(["preview", "balanced", "quality"]);
    expect(el.querySelector<HTMLSelectElement>("select[name=preset]")!.value).toBe("balanced");
    const it = el.querySelector<HTMLInputElement>("[data-option=iterations]")!;
    expect(it.type).toBe("number");
    expect(it.value).toBe("3000");
    expect(it.min).toBe("100");
    expect(it.max).toBe("100000");
    expect(el.querySelector<HTMLInputElement>("[data-option=white_background]")!.type).toBe("checkbox");
    expect(el.querySelector<HTMLSelectElement>("[data-option=sh_degree]")!.value).toBe("3");
    // Every control has a label.
    for (const input of el.querySelectorAll("[data-option]")) expect(el.querySelector(`label[for="${input.id}"]`)).not.toBeNull();
    expect(f.value()).toEqual({ method: "gaussians", preset: "balanced" });
  });

  it("sends only changed options, typed", () => {
    const f = renderOptionsForm(doc, "gaussians");
    f.element.querySelector<HTMLInputElement>("[data-option=iterations]")!.value = "500";
    f.element.querySelector<HTMLInputElement>("[data-option=white_background]")!.checked = true;
    f.element.querySelector<HTMLSelectElement>("[data-option=sh_degree]")!.value = "1";
    f.element.querySelector<HTMLSelectElement>("select[name=preset]")!.value = "preview";
    expect(f.value()).toEqual({ method: "gaussians", preset: "preview", options: { iterations: 500, white_background: true, sh_degree: "1" } });
  });

  it("rejects out-of-range and non-integer values", () => {
    const f = renderOptionsForm(doc, "gaussians");
    const it = f.element.querySelector<HTMLInputElement>("[data-option=iterations]")!;
    it.value = "5";
    expect(() => f.value()).toThrow(/at least 100/);
    it.value = "150.5";
    expect(() => f.value()).toThrow(/whole number/);
  });

  it("re-renders when the method changes", () => {
    const f = renderOptionsForm(doc);
    expect(f.method()).toBe("sfm");
    expect(f.element.querySelectorAll("[data-option]")).toHaveLength(0);
    const sel = f.element.querySelector<HTMLSelectElement>("select[name=method]")!;
    sel.value = "gaussians";
    sel.dispatchEvent(new Event("change"));
    expect(f.element.querySelectorAll("[data-option]")).toHaveLength(5);
    expect(f.value().method).toBe("gaussians");
  });
});

describe("option types", () => {
  it("accepts JSON-Schema style type names and leaves `preset` to the preset selector", () => {
    const d: Options = { methods: [{ method: "gaussians", presets: [{ name: "preview" }], options: [
      { name: "preset", type: "string", default: "balanced" },
      { name: "max_seconds", type: "number" as Option["type"], default: null },
      { name: "max_gaussians", type: "integer" as Option["type"], default: null, min: 1000 },
    ] }] };
    const f = renderOptionsForm(d);
    expect(f.element.querySelector("[data-option=preset]")).toBeNull();
    const ms = f.element.querySelector<HTMLInputElement>("[data-option=max_seconds]")!;
    expect(ms.type).toBe("number");
    expect(ms.value).toBe("");
    expect(f.value()).toEqual({ method: "gaussians", preset: "preview" });
    ms.value = "30.5";
    f.element.querySelector<HTMLInputElement>("[data-option=max_gaussians]")!.value = "5000";
    expect(f.value()).toEqual({ method: "gaussians", preset: "preview", options: { max_seconds: 30.5, max_gaussians: 5000 } });
  });
});
