"""A retrieval shortlist without a downloaded vocabulary tree: a small bag of visual words built from the
set's own SIFT descriptors (k-means), TF-IDF image vectors, and each image's nearest neighbours by cosine
similarity. Used for large sets (pairs grow as n·k, not n²) and for loop closure in videos."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _descriptors(db_path: Path, per_image: int) -> tuple[list[str], list[np.ndarray]]:
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        names, descs = [], []
        for im in images:
            d = db.read_descriptors(im.image_id)
            arr = np.asarray(d.data if hasattr(d, "data") else d, dtype=np.float32)
            if arr.ndim != 2 or len(arr) == 0:
                arr = np.zeros((0, 128), np.float32)
            names.append(im.name)
            descs.append(arr[:per_image])  # COLMAP stores features sorted by scale: keep the larger ones
    finally:
        db.close()
    return names, descs


def write_pairs(db_path: Path, pairs_path: Path, k: int, min_index_gap: int = 0, words: int = 256,
                per_image: int = 1500, seed: int = 0) -> int:
    """Write `name1 name2` lines for each image's k most similar images; returns the number of pairs."""
    import cv2

    names, descs = _descriptors(db_path, per_image)
    n = len(names)
    if n < 2:
        pairs_path.write_text("")
        return 0
    rng = np.random.default_rng(seed)
    sample = np.concatenate([d[rng.permutation(len(d))[:200]] for d in descs if len(d)])
    if len(sample) < words:
        words = max(2, len(sample) // 2)
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 15, 1e-3)
    _, _, centres = cv2.kmeans(sample.astype(np.float32), words, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    c2 = (centres ** 2).sum(1)
    H = np.zeros((n, words), np.float32)
    for i, d in enumerate(descs):
        if not len(d):
            continue
        dist = c2[None, :] - 2 * d @ centres.T
        w = np.argmin(dist, axis=1)
        H[i] = np.bincount(w, minlength=words)
    df = (H > 0).sum(0)
    idf = np.log((n + 1) / (df + 1))
    H = H / np.maximum(H.sum(1, keepdims=True), 1) * idf[None]
    H /= np.maximum(np.linalg.norm(H, axis=1, keepdims=True), 1e-12)
    S = H @ H.T
    np.fill_diagonal(S, -np.inf)
    if min_index_gap > 0:
        idx = np.arange(n)
        S[np.abs(idx[:, None] - idx[None]) <= min_index_gap] = -np.inf
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        order = np.argsort(-S[i])[:k]
        for j in order:
            if np.isfinite(S[i, j]):
                pairs.add((min(i, j), max(i, j)))
    pairs_path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in sorted(pairs)))
    return len(pairs)
