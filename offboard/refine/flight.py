"""Structure refinement of every submap of a flight, as independent tasks (:mod:`offboard.executor`), and the merged
map.

Each task reads what it needs from shared storage: the submap's folder in the flight folder (its keyframe images,
validated again: a submap that fails is skipped and reported, the others are refined) and its adjusted Gaussians in
the output folder (``submaps/submap_NNNN.ply``); the spec carries the optimised keyframe poses as numbers. It writes
``refined/submap_NNNN.ply``. The seed of a submap's task is derived from ``gs.seed`` and the submap id, so that any
executor gives the same maps for the same ``offboard.threads_per_task``.

The merged map (``map.ply``): every refined submap's Gaussians (a submap that was not refined: its adjusted spheres as
ellipsoids), in the optimised world frame. Submaps overlap: neighbours at their shared boundary keyframe (the next
submap is seeded again from that keyframe's view; both are refined against its image) and wherever the flight came
back. The merged map keeps every copy: dropping the later submap's boundary Gaussians would leave holes (on the urban
benchmark flight the earlier submap holds a tenth as many of that keyframe's Gaussians: it seeded only what its own
keyframes left uncovered), and keeping each place only from the submap whose
nearest keyframe sees it gained nothing measurable (the indoor benchmark flight: -0.1 dB). What the overlap costs is
measured: the merged map's held-out PSNR beside each submap's own render (``tools.bench.refine``).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numba
import numpy as np
import torch

from onboard.config import Config, RefineConfig
from onboard.errors import InputError
from onboard.geometry.camera import PinholeIntrinsics
from onboard.splat.gaussians import GaussianMap
from onboard.splat.ply import load_ply, save_ply
from onboard.submap.format import Submap, read_submap, submap_folder

from ..executor import local_workers, run_tasks
from .structure import refine_gaussians, to_ellipsoids, training_views

Progress = Callable[[str], None]
SEED_STRIDE = 100_003  # a prime: the submaps of neighbouring seeds get distinct streams


def task_spec(flight_dir: str | Path, submap: Submap, out_dir: str | Path, intrinsics: PinholeIntrinsics,
              cfg: Config) -> dict:
    """The JSON-like spec of refining ``submap`` (adjusted: its database holds the optimised poses)."""
    name = submap_folder(submap.submap_id)
    db = submap.keyframes
    return {"name": name, "submap_id": submap.submap_id, "submap_folder": str(Path(flight_dir) / name),
            "gaussians_ply": str(Path(out_dir) / "submaps" / f"{name}.ply"),
            "out_ply": str(Path(out_dir) / "refined" / f"{name}.ply"),
            "poses": {str(int(k)): db.T_world_cam[row].reshape(-1).tolist() for row, k in enumerate(db.ids.tolist())},
            "intrinsics": [intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width,
                           intrinsics.height],
            "refine": cfg.refine.model_dump(), "seed": cfg.gs.seed * SEED_STRIDE + submap.submap_id,
            "threads": cfg.offboard.threads_per_task}


def refine_task(spec: dict) -> dict:
    """Refine one submap as ``spec`` says (see the module docstring); returns its status and statistics."""
    numba.set_num_threads(min(spec["threads"], numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(spec["threads"])
    base = {"name": spec["name"], "submap_id": spec["submap_id"], "out_ply": spec["out_ply"]}
    try:
        submap = read_submap(spec["submap_folder"], with_images=True)
        gaussians = load_ply(spec["gaussians_ply"], isotropic=None)
    except InputError as e:
        return {**base, "status": "skipped", "reason": str(e)}
    db = submap.keyframes
    poses = np.stack([np.asarray(spec["poses"].get(str(int(k)), db.T_world_cam[row].reshape(-1)),
                                 np.float64).reshape(4, 4) for row, k in enumerate(db.ids.tolist())])
    submap = replace(submap, keyframes=replace(db, T_world_cam=poses))
    cfg = RefineConfig(**spec["refine"])
    fx, fy, cx, cy, w, h = spec["intrinsics"]
    views = training_views(submap, PinholeIntrinsics(fx, fy, cx, cy, int(w), int(h)), cfg.render_scale)
    if not views:
        return {**base, "status": "skipped", "reason": "no keyframe image was kept (store.keyframe_images)"}
    refined, stats = refine_gaussians(gaussians, views, cfg, seed=spec["seed"])
    Path(spec["out_ply"]).parent.mkdir(parents=True, exist_ok=True)
    save_ply(refined, spec["out_ply"])
    return {**base, "status": "refined", **stats.as_dict()}


def refine_submaps(flight_dir: str | Path, submaps: list[Submap], out_dir: str | Path, intrinsics: PinholeIntrinsics,
                   cfg: Config, progress: Progress = lambda _m: None) -> list[dict]:
    """Refine every submap (their adjusted PLYs already in ``out_dir/submaps/``) with the configured executor; one
    result per submap, in order (``status`` refined or skipped, with ``reason``)."""
    specs = [task_spec(flight_dir, m, out_dir, intrinsics, cfg) for m in submaps]
    if cfg.offboard.executor == "local" and min(local_workers(cfg.offboard), len(specs)) <= 1:
        for spec in specs:  # one at a time in this process: every core for each
            spec["threads"] = max(spec["threads"], os.cpu_count() or 1)
    progress(f"refinement: {len(specs)} submaps x {cfg.refine.iterations} iterations on {cfg.offboard.executor} "
             f"({specs[0]['threads'] if specs else 0} thread(s) per task)")
    return run_tasks(refine_task, specs, cfg.offboard, lambda m: progress(f"refinement: {m}"))


def merge_maps(maps: list[GaussianMap]) -> GaussianMap:
    """One anisotropic map holding every Gaussian of ``maps`` (spheres as ellipsoids), in their order."""
    parts = [to_ellipsoids(m) for m in maps if len(m)]
    if not parts:
        return GaussianMap.create(np.zeros((0, 3)), np.zeros((0, 3)) + 1, np.zeros((0, 3)), np.zeros(0))
    cat = [torch.cat([getattr(p, name).detach() for p in parts]) for name in
           ("means", "log_scales", "quats", "colors", "logit_opacities")]
    return GaussianMap(*[t.requires_grad_(True) for t in cat], torch.cat([p.keyframe_ids for p in parts]))


def merged_map(results: list[dict], submaps: list[Submap]) -> GaussianMap:
    """The flight's merged map from the refinement ``results`` (refined PLYs) and, for a submap not refined, its
    adjusted Gaussians."""
    by_id = {r["submap_id"]: r for r in results}
    maps = []
    for m in submaps:
        r = by_id.get(m.submap_id)
        maps.append(load_ply(r["out_ply"]) if r is not None and r["status"] == "refined" else m.gaussians)
    return merge_maps(maps)
