"""Gaussian rasterizer speed on CPU: forward + backward of color + depth + silhouette (2 threads),
the pure-torch reference in the same run, first-call (JIT) time, workspace memory, 1 -> 2 threads,
and a tracking step (the map frozen, the gradient to the pose only).

Scenes: N Gaussians (anisotropic, random orientations) filling the view of a camera at 2-12 m,
sized so that the image is covered several times over (a mapping-like workload).

    python -m tools.bench.splat [--quick]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

from onboard.geometry.camera import PinholeIntrinsics
from onboard.splat import GaussianMap, render
from onboard.splat import cpu_kernel

COLD_START = ("import time; t = time.perf_counter(); from tools.bench.splat import scene, step; "
              "g, c = scene(200, 64, 48); step(g, c, 'cpu'); print(time.perf_counter() - t)")
CASES = [((320, 240), 20_000), ((320, 240), 100_000), ((640, 480), 200_000), ((620, 188), 100_000)]
TARGET_MS = {0: 25, 1: 60, 2: 200, 3: 80}


def scene(n: int, width: int, height: int, seed: int = 0) -> tuple[GaussianMap, PinholeIntrinsics]:
    f = 0.8 * width
    cam = PinholeIntrinsics(f, f, width / 2 - 0.5, height / 2 - 0.5, width, height)
    g = torch.Generator().manual_seed(seed)
    z = 2 + 10 * torch.rand(n, generator=g)
    x = (torch.rand(n, generator=g) - 0.5) * width / f * z * 1.1
    y = (torch.rand(n, generator=g) - 0.5) * height / f * z * 1.1
    # about 4 px sigma at the median depth: each pixel sees tens of Gaussians
    scales = (0.004 + 0.006 * torch.rand(n, 3, generator=g)) * z[:, None] * (20_000 / n) ** 0.5 * (width / 320)
    gm = GaussianMap.create(torch.stack([x, y, z], 1), scales, torch.rand(n, 3, generator=g),
                            0.2 + 0.7 * torch.rand(n, generator=g), quats=torch.randn(n, 4, generator=g))
    return gm, cam


def step(gm: GaussianMap, cam: PinholeIntrinsics, backend: str, pose_delta: torch.Tensor | None = None) -> None:
    """One optimisation step's rendering: the gradients emptied (as an optimizer's ``zero_grad`` does), render,
    loss, backward. With ``pose_delta`` (6,) and the map frozen: a tracking step (gradient to the pose only)."""
    for p in [*gm.parameters().values(), pose_delta]:
        if p is not None:
            p.grad = None
    out = render(gm, cam, torch.eye(4), pose_delta=pose_delta, background=(0.0, 0.0, 0.0), backend=backend)
    loss = out.color.sum() + out.depth.sum() + out.silhouette.sum()
    loss.backward()


def tracking_step_ms(gm: GaussianMap, cam: PinholeIntrinsics) -> float:
    """Median ms of a tracking step (the map frozen, the gradient to the pose only), 2 threads."""
    frozen = dataclasses.replace(gm, **{name: p.detach() for name, p in gm.parameters().items()})
    delta = torch.zeros(6, requires_grad=True)
    return timed(lambda: step(frozen, cam, "cpu", delta), 7)[0]


def timed(fn, repeats: int) -> tuple[float, float]:
    """(median, best) ms of ``repeats`` calls after a warm-up call. The best shows what the code does when the
    shared machine's other load leaves it alone; the median what a run meets."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="first case only")
    a = p.parse_args(argv)
    torch.set_num_threads(2)
    cpu_kernel.set_threads(2)
    # both in new processes on one fresh cache folder: the first compiles and fills it, the second loads from it.
    # (Timing this process instead, on the cache beside the sources, compiles again whenever a kernel source's
    # mtime or size has changed since that cache was written: numba keys its cache index on them.)
    env = {**os.environ, "NUMBA_CACHE_DIR": tempfile.mkdtemp(prefix="lsg-numba-")}
    cold_s, warm_s = (float(subprocess.run([sys.executable, "-c", COLD_START], capture_output=True, text=True,
                                           check=True, env=env).stdout) for _ in range(2))
    print(f"first call in a new process: {cold_s:.1f} s with an empty numba cache (compile), {warm_s:.1f} s with the "
          f"cache it left\n")
    print("| case | target | cpu kernel, 2 threads: median (best) of 7 | 1 thread | pure torch | torch / kernel "
          "| pairs | workspace | tracking step (pose only) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for i, ((w, h), n) in enumerate(CASES[:1] if a.quick else CASES):
        gm, cam = scene(n, w, h)
        cpu_kernel.set_threads(2)
        kernel_ms, best_ms = timed(lambda: step(gm, cam, "cpu"), 7)
        cpu_kernel.set_threads(1)
        one_ms = timed(lambda: step(gm, cam, "cpu"), 3)[0]
        cpu_kernel.set_threads(2)
        torch_ms = timed(lambda: step(gm, cam, "reference"), 1)[0] if i == 0 else float("nan")
        tracking_ms = tracking_step_ms(gm, cam)
        with torch.no_grad():
            from onboard.splat.projection import project

            pr = project(gm, cam.fx, cam.fy, cam.cx, cam.cy, w, h, torch.eye(4))
            order = np.argsort(pr.depths.numpy(), kind="stable")
            _, pairs = cpu_kernel.bin_gaussians(pr.means2d.numpy(), pr.conics.numpy(),
                                                cpu_kernel.alpha_limits(gm.opacities.numpy()),
                                                pr.radii.numpy(), order, w, h, 2)
        # per-pair gradient slots + pair list + per-pixel state of forward/backward
        workspace_mb = (pairs.size * (cpu_kernel.PAIR_GRADS * 4 + 4) + w * h * (3 * 4 + 4 + 4 + 4)) / 1e6
        ratio = torch_ms / kernel_ms
        torch_txt = "not run (minutes)" if np.isnan(torch_ms) else f"{torch_ms:.0f} ms"
        ratio_txt = "" if np.isnan(ratio) else f"{ratio:.1f}x"
        print(f"| {w}x{h}, {n // 1000}k | <= {TARGET_MS[i]} ms | {kernel_ms:.0f} ms ({best_ms:.0f}) "
              f"| {one_ms:.0f} ms ({one_ms / kernel_ms:.2f}x) | {torch_txt} | {ratio_txt} | {pairs.size / 1e6:.2f} M | "
              f"{workspace_mb:.0f} MB | {tracking_ms:.0f} ms |", flush=True)


if __name__ == "__main__":
    main()
