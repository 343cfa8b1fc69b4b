"""Place recognition without a network: VLAD of each keyframe's ALIKED descriptors over a codebook fitted on the
flight's own keyframes (faiss k-means), searched by inner product (faiss).

VLAD (Jegou et al. 2010, with the intra-normalisation of Arandjelovic and Zisserman 2013): each descriptor's residual
to its nearest codeword is summed per codeword, each codeword's sum L2-normalised, the whole signed-square-rooted and
L2-normalised: a (C * D,) unit vector; two views of the same place have a high inner product.
"""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np


def fit_codebook(descriptors: np.ndarray, size: int, seed: int = 0, samples: int = 50000) -> np.ndarray:
    """(C, D) float32 codewords: k-means of (at most ``samples`` of) ``descriptors`` (N, D)."""
    x = np.ascontiguousarray(descriptors, np.float32)
    if len(x) < size:
        raise ValueError(f"{len(x)} descriptors cannot fit a codebook of {size} words")
    rng = np.random.default_rng(seed)
    if len(x) > samples:
        x = x[rng.choice(len(x), samples, replace=False)]
    kmeans = faiss.Kmeans(x.shape[1], size, niter=25, seed=seed, verbose=False, spherical=True)
    kmeans.train(x)
    return np.ascontiguousarray(kmeans.centroids, np.float32)


def vlad(descriptors: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(C * D,) float32 unit VLAD vector of one keyframe's descriptors (N, D); zeros when N is 0."""
    c, d = codebook.shape
    out = np.zeros((c, d), np.float32)
    x = np.asarray(descriptors, np.float32)
    if len(x):
        nearest = np.argmax(x @ codebook.T, axis=1)  # unit vectors: the nearest is the largest inner product
        np.add.at(out, nearest, x - codebook[nearest])
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.where(norms > 0, out / np.maximum(norms, 1e-12), 0.0).ravel()
    out = np.sign(out) * np.sqrt(np.abs(out))
    n = np.linalg.norm(out)
    return (out / n if n > 0 else out).astype(np.float32)


@dataclass(frozen=True)
class Candidate:
    """query, match: node indices (match older); score: VLAD inner product in [-1, 1]."""

    query: int
    match: int
    score: float


def loop_candidates(global_descriptors: np.ndarray, stamps_ns: np.ndarray, submaps: list[set[int]], top_k: int,
                    exclude_recent_s: float) -> list[Candidate]:
    """For every keyframe (G (M, E) unit rows, stamps (M,), the submaps each belongs to), its ``top_k`` most similar
    older keyframes that share no submap with it and are at least ``exclude_recent_s`` older, best first."""
    g = np.ascontiguousarray(global_descriptors, np.float32)
    m = len(g)
    if m < 2:
        return []
    index = faiss.IndexFlatIP(g.shape[1])
    index.add(g)
    scores, neighbours = index.search(g, m)  # all of them, ranked: the filter below needs to look past the nearest
    out = []
    recent_ns = exclude_recent_s * 1e9
    for q in range(m):
        kept = 0
        for score, j in zip(scores[q], neighbours[q]):
            if kept >= top_k:
                break
            if j < 0 or stamps_ns[q] - stamps_ns[j] < recent_ns or submaps[q] & submaps[j]:
                continue
            out.append(Candidate(q, int(j), float(score)))
            kept += 1
    return out
