// How files are grouped into upload requests.

export interface PlanLimits {
  batchFiles: number;
  batchBytes: number;
  chunkThreshold: number;
}

export interface FileLike {
  name: string;
  size: number;
  type?: string;
}

export type Request<T> = { kind: "multipart"; files: T[] } | { kind: "chunked"; file: T };

export function isArchiveOrVideo(f: FileLike): boolean {
  return /^video\//.test(f.type ?? "") || /\.(zip|mp4|mov|m4v|webm|mkv|avi)$/i.test(f.name);
}

/**
 * Small images go several to a multipart request (up to batchFiles / batchBytes); files at least
 * chunkThreshold bytes go alone through the resumable chunked upload; zips and videos go alone.
 */
export function planRequests<T extends FileLike>(files: T[], lim: PlanLimits): Request<T>[] {
  const out: Request<T>[] = [];
  let batch: T[] = [];
  let bytes = 0;
  const flush = () => {
    if (batch.length) out.push({ kind: "multipart", files: batch });
    batch = [];
    bytes = 0;
  };
  for (const f of files) {
    if (f.size >= lim.chunkThreshold) {
      out.push({ kind: "chunked", file: f });
      continue;
    }
    if (isArchiveOrVideo(f)) {
      out.push({ kind: "multipart", files: [f] });
      continue;
    }
    if (batch.length >= lim.batchFiles || (batch.length && bytes + f.size > lim.batchBytes)) flush();
    batch.push(f);
    bytes += f.size;
  }
  flush();
  return out;
}
