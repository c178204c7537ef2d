import { describe, expect, it } from "vitest";
import { growthNote, stopReason } from "./jobUi";

describe("why training stopped and how big the model grew", () => {
  it("says plateau, budget or the raw reason", () => {
    expect(stopReason({ stopped_because: "plateau" })).toContain("plateau");
    expect(stopReason({ stopped_because: "budget" })).toContain("time budget");
    expect(stopReason({ stopped_because: "something_new" })).toBe("something_new");
    expect(stopReason({})).toBeNull();
  });
  it("explains the auto preset's sizing and growth", () => {
    const sizing = { from: "pixels_per_view", budget: 128000 };
    expect(growthNote({ sizing, growth: { stopped: "psnr", n: 91234, gain_db: 0.042 } }))
      .toBe("growth stopped at 91,234: a round gained only 0.04 dB; ceiling 128,000 (from pixels per view)");
    expect(growthNote({ sizing, growth: { stopped: "budget", n: 127000 } })).toContain("grew to the ceiling 128,000");
    expect(growthNote({ sizing: { from: "sfm_points", budget: 60000 }, growth: { stopped: "schedule" } })).toContain("SfM points");
    expect(growthNote({ psnr: 30 })).toBeNull();
    const byViews = growthNote({ sizing: { from: "views", views: 43, budget: 60200, seconds: 258 }, growth: { stopped: "schedule" } });
    expect(byViews).toContain("ceiling 60,200 (from 43 views)");
    expect(byViews).toContain("258 s of training sized from the views");
    // auto's two-round window, on an SfM scene sized by its pixels
    expect(growthNote({ sizing: { from: "pixels_per_view", budget: 120000, by_points: 26484 },
      growth: { stopped: "psnr", n: 93657, gain_db: -0.2, window: 2 } }))
      .toBe("growth stopped at 93,657: the last 2 rounds gained only -0.20 dB; ceiling 120,000 (from pixels per view, "
        + "more than the SfM points' 26,484)");
    const pruned = growthNote({ sizing, growth: { stopped: "psnr", n: 93000, gain_db: 0.02, refine_until: 262.4 },
      sh_pruning: { from: 3, to: 1, cost_db: 0.06 } });
    expect(pruned).toContain("refined until 262 s");
    expect(pruned).toContain("SH degree 3 → 1");
    const sparse = growthNote({ sizing, growth: { stopped: "psnr", n: 76695, gain_db: 0.12 },
      sh_pruning: { from: 3, to: 3, cost_db: 0, mode: "sparse", share: 0.8, rows: 18036, of: 76676,
        sparse_cost_db: 0.0318 } });
    expect(sparse).toContain("SH degree 3 on 18,036 of 76,676 gaussians (80 % of the view-dependent colour; "
      + "dropping them elsewhere cost 0.03 dB held-out)");
    expect(sparse).not.toContain("→");
    expect(stopReason({ stopped_because: "refined" })).toContain("refinement");
    const tri = growthNote({ sizing, growth: { stopped: "schedule" }, init: { from: "triangulated", points: 8466 } });
    expect(tri).toMatch(/^started from 8,466 points triangulated from the known poses; grew on schedule/);
    expect(growthNote({ sizing, growth: { stopped: "schedule" }, init: { from: "sfm_points", points: 9 } }))
      .toMatch(/^grew on schedule/);
  });
});
