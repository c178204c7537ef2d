// Keeps at most one frame request in flight; newer poses replace the pending one and
// frames older than the newest one drawn are dropped.

export interface FrameRequest {
  pose: number[];
  w: number;
  h: number;
  fov: number;
  seq: number;
  moving?: boolean;
}

export type Send = (req: FrameRequest) => void;

export class LatestFrameScheduler {
  private seq = 0;
  private pending: Omit<FrameRequest, "seq"> | null = null;
  inflight: FrameRequest | null = null;
  private sentAt = 0;
  lastDrawnSeq = -1;
  dropped = 0;
  drawn = 0;

  constructor(
    private send: Send,
    private timeoutMs = 5000,
    private now: () => number = () => performance.now(),
  ) {}

  /** Asks for a frame; replaces any request that has not been sent yet. */
  request(pose: number[], w: number, h: number, fov: number, moving = false): void {
    this.pending = { pose, w, h, fov, moving };
    this.pump();
  }

  get hasPending(): boolean {
    return this.pending !== null;
  }

  private pump(): void {
    if (this.inflight || !this.pending) return;
    this.seq += 1;
    this.inflight = { ...this.pending, seq: this.seq };
    this.pending = null;
    this.sentAt = this.now();
    this.send(this.inflight);
  }

  /**
   * A frame for `seq` arrived. Returns true when it should be drawn: it is not older than the newest
   * frame drawn (the same seq again is a server-side refresh of the view, e.g. a new checkpoint).
   */
  frame(seq: number | undefined | null): boolean {
    const s = seq ?? this.inflight?.seq ?? this.lastDrawnSeq;
    const fresh = s >= this.lastDrawnSeq;
    if (fresh) {
      this.lastDrawnSeq = s;
      this.drawn += 1;
    } else {
      this.dropped += 1;
    }
    if (this.inflight && s >= this.inflight.seq) {
      this.inflight = null;
      this.pump();
    }
    return fresh;
  }

  /** The in-flight request failed (or the transport changed): release it and send the next. */
  fail(): void {
    this.inflight = null;
    this.pump();
  }

  /** Resends after a lost answer. Call periodically. */
  tick(): void {
    if (this.inflight && this.now() - this.sentAt > this.timeoutMs) {
      const lost = this.inflight;
      this.inflight = null;
      if (!this.pending) this.pending = { pose: lost.pose, w: lost.w, h: lost.h, fov: lost.fov };
      this.pump();
    }
  }
}

const LOW_MAX_W = 320;
const FULL_MAX_W = 960;

/** Frame size for a view of cssW×cssH CSS pixels: small while the camera moves, sharp when still. */
export function frameSize(cssW: number, cssH: number, dpr: number, moving: boolean): { w: number; h: number } {
  const aspect = cssW > 0 && cssH > 0 ? cssW / cssH : 4 / 3;
  const limit = moving ? LOW_MAX_W : FULL_MAX_W;
  // The longer side is capped at `limit`.
  let long = Math.min(limit, Math.max(cssW, cssH) * (moving ? 1 : dpr));
  long = Math.max(16, Math.round(long));
  const w = aspect >= 1 ? long : Math.round(long * aspect);
  const hh = aspect >= 1 ? Math.round(long / aspect) : long;
  return { w: Math.max(16, Math.min(1920, w)), h: Math.max(16, Math.min(1920, hh)) };
}

