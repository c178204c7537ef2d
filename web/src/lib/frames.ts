// Keeps at most one frame request in flight; newer poses replace the pending one and
// frames older than the newest one drawn are dropped.

export interface FrameRequest {
  pose: number[];
  w: number;
  h: number;
  fov: number;
  seq: number;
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
  request(pose: number[], w: number, h: number, fov: number): void {
    this.pending = { pose, w, h, fov };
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

  /** A frame for `seq` arrived. Returns true when it should be drawn (it is not stale). */
  frame(seq: number | undefined): boolean {
    const s = seq ?? this.inflight?.seq ?? this.lastDrawnSeq + 1;
    const fresh = s > this.lastDrawnSeq;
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
