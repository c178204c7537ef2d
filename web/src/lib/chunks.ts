// Chunked, resumable uploads: init → PUT parts → commit (see /api/v1/scenes/{id}/uploads).

export const PART_SIZE = 8 * 1024 * 1024;
/** Files at least this large go through the chunked upload. */
export const CHUNK_THRESHOLD = 16 * 1024 * 1024;

export interface Part {
  index: number;
  start: number;
  end: number; // exclusive
}

export function planParts(size: number, partSize: number): Part[] {
  if (!(size > 0)) return [];
  if (!(partSize > 0)) throw new Error("part size must be positive");
  const parts: Part[] = [];
  for (let i = 0, start = 0; start < size; i++, start += partSize) {
    parts.push({ index: i, start, end: Math.min(size, start + partSize) });
  }
  return parts;
}

export function missingParts(plan: Part[], received: Iterable<number>): Part[] {
  const got = new Set(received);
  return plan.filter((p) => !got.has(p.index));
}

export function receivedBytes(plan: Part[], received: Iterable<number>): number {
  const got = new Set(received);
  return plan.reduce((n, p) => (got.has(p.index) ? n + (p.end - p.start) : n), 0);
}

export interface FileKey {
  name: string;
  size: number;
  lastModified?: number;
}

export function resumeKey(sceneId: string, f: FileKey): string {
  return `photofield.upload:${sceneId}:${f.name}:${f.size}:${f.lastModified ?? 0}`;
}

export interface KV {
  getItem(k: string): string | null;
  setItem(k: string, v: string): void;
  removeItem(k: string): void;
}

export interface Session {
  id: string;
  size: number;
  part_size: number;
  parts_received: number[];
  complete?: boolean;
}

export interface ChunkTransport<R> {
  create(name: string, size: number, partSize: number): Promise<Session>;
  /** The session, or null when the server no longer knows it. */
  get(id: string): Promise<Session | null>;
  put(id: string, part: Part, onProgress: (loaded: number) => void): Promise<void>;
  commit(id: string): Promise<R>;
}

/**
 * Uploads `file` in parts, resuming a session remembered in `store` for the same scene and file.
 * `onProgress` gets bytes known to be on the server plus bytes of the current part sent so far.
 */
export async function uploadChunked<R>(
  sceneId: string,
  file: FileKey,
  t: ChunkTransport<R>,
  store: KV,
  onProgress: (sent: number, total: number) => void = () => {},
  partSize = PART_SIZE,
): Promise<{ result: R; resumed: boolean; sentParts: number[] }> {
  const key = resumeKey(sceneId, file);
  let session: Session | null = null;
  const known = store.getItem(key);
  if (known) session = await t.get(known).catch(() => null);
  const resumed = !!session;
  if (!session || session.size !== file.size) {
    session = await t.create(file.name, file.size, partSize);
    store.setItem(key, session.id);
  }
  const plan = planParts(file.size, session.part_size);
  let done = receivedBytes(plan, session.parts_received);
  onProgress(done, file.size);
  const sentParts: number[] = [];
  for (const part of missingParts(plan, session.parts_received)) {
    await t.put(session.id, part, (loaded) => onProgress(done + Math.min(loaded, part.end - part.start), file.size));
    done += part.end - part.start;
    sentParts.push(part.index);
    onProgress(done, file.size);
  }
  const result = await t.commit(session.id);
  store.removeItem(key);
  return { result, resumed, sentParts };
}
