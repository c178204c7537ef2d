import { describe, expect, it } from "vitest";
import { ApiError, problemFromText, problemMessage } from "./client";

describe("problem documents", () => {
  it("carry code, hint and the per-field errors", () => {
    const e = new ApiError(422, { type: "t", title: "Unprocessable", status: 422, code: "VALIDATION_ERROR", detail: "Invalid job options.", hint: "h",
      errors: [{ loc: ["body", "options", "max_seconds"], msg: "invalid value 30" } as unknown as Record<string, never>] });
    expect(e.code).toBe("VALIDATION_ERROR");
    expect(e.hint).toBe("h");
    expect(e.message).toBe("Invalid job options. options.max_seconds: invalid value 30");
    expect(problemMessage(undefined)).toBe("");
  });
  it("parse from response text, or fall back to the text", () => {
    expect(problemFromText(404, '{"type":"x","title":"Not found","status":404,"code":"NOT_FOUND"}').code).toBe("NOT_FOUND");
    const e = problemFromText(502, "<html>Bad gateway</html>");
    expect(e.code).toBe("HTTP_502");
    expect(e.message).toContain("Bad gateway");
  });
});
