"""Gaussian maps in the original 3DGS PLY layout (binary little-endian), as splat viewers read them.

Vertex properties, all float32: ``x y z``, ``nx ny nz`` (zeros), ``f_dc_0..2`` (degree-0 spherical
harmonics: rgb = 0.5 + C0 * f_dc), ``opacity`` (logit), ``scale_0..2`` (log; an isotropic map
writes three equal scales), ``rot_0..3`` (w x y z). The keyframe id of each Gaussian is kept in an
extra ``keyframe_id`` int32 property, which viewers ignore. Loading checks the header, the
property types, the vertex count against the file size and that every value is finite, and
names the file in its error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..io.atomic import replace_file
from .gaussians import GaussianMap

SH_C0 = 0.28209479177387814
FLOAT_FIELDS = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
                + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
DTYPE = np.dtype([(name, "<f4") for name in FLOAT_FIELDS] + [("keyframe_id", "<i4")])


class PlyError(InputError):
    """A PLY file that is not a readable Gaussian map; the message names the file."""

    def __init__(self, path, message: str):
        super().__init__(f"{path}: {message}")


def ply_bytes(gaussians: GaussianMap) -> bytes:
    """``gaussians`` as the bytes of a 3DGS PLY file."""
    n = len(gaussians)
    with torch.no_grad():
        rows = np.zeros(n, dtype=DTYPE)
        means = gaussians.means.detach().cpu().numpy()
        f_dc = (gaussians.colors.detach().cpu().numpy() - 0.5) / SH_C0
        log_scales = gaussians.log_scales.detach().expand(n, 3).cpu().numpy()
        quats = gaussians.rotations.detach().cpu().numpy()
        for i, axis in enumerate("xyz"):
            rows[axis] = means[:, i]
        for i in range(3):
            rows[f"f_dc_{i}"] = f_dc[:, i]
            rows[f"scale_{i}"] = log_scales[:, i]
        for i in range(4):
            rows[f"rot_{i}"] = quats[:, i]
        rows["opacity"] = gaussians.logit_opacities.detach().cpu().numpy()
        rows["keyframe_id"] = gaussians.keyframe_ids.cpu().numpy()
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in FLOAT_FIELDS] + ["property int keyframe_id", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + rows.tobytes()


def save_ply(gaussians: GaussianMap, path: str | Path) -> None:
    """Write ``gaussians`` to ``path`` atomically (the old file or the new one, never half of one)."""
    replace_file(path, ply_bytes(gaussians))


def _parse_header(path, data: bytes) -> tuple[int, list[tuple[str, str]], int]:
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise PlyError(path, "not a PLY file (no 'ply' magic or no end_header)")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise PlyError(path, "only binary_little_endian PLY is read")
    count, props, in_vertex = None, [], False
    for line in lines[1:]:
        parts = line.split()
        if parts[:2] == ["element", "vertex"] and len(parts) == 3:
            if not parts[2].isdigit() or len(parts[2]) > 12:
                raise PlyError(path, f"bad vertex count {parts[2][:20]!r}")
            count, in_vertex = int(parts[2]), True
        elif parts[:1] == ["element"]:
            in_vertex = False
        elif parts[:1] == ["property"] and in_vertex:
            if len(parts) != 3:
                raise PlyError(path, f"unsupported property line {line!r}")
            if any(name == parts[2] for name, _ in props):
                raise PlyError(path, f"property {parts[2][:40]!r} appears twice")
            props.append((parts[2], parts[1]))
    if count is None:
        raise PlyError(path, "no vertex element")
    return count, props, end + len(b"end_header\n")


def load_ply(path: str | Path, isotropic: bool | None = None) -> GaussianMap:
    """Read a 3DGS PLY (from this project or another 3DGS tool); ``isotropic`` None: isotropic when all three
    scales are equal. Higher-order SH coefficients (``f_rest_*``) are ignored."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PlyError(path, f"cannot read: {e.strerror or e}") from None
    return parse_ply(data, path, isotropic)


def parse_ply(data: bytes, path: str | Path = "<bytes>", isotropic: bool | None = None) -> GaussianMap:
    """:func:`load_ply` of a file's bytes already read (``path`` names it in errors)."""
    count, props, offset = _parse_header(path, data)
    types = {"float": "<f4", "float32": "<f4", "double": "<f8", "int": "<i4", "int32": "<i4", "uint": "<u4",
             "uchar": "u1", "uint8": "u1", "short": "<i2", "ushort": "<u2", "char": "i1"}
    for name, kind in props:
        if kind not in types:
            raise PlyError(path, f"property {name} has unsupported type {kind}")
    dtype = np.dtype([(name, types[kind]) for name, kind in props])
    missing = [f for f in FLOAT_FIELDS if f not in dtype.names and not f.startswith("n")]
    if missing:
        raise PlyError(path, f"missing properties {missing}")
    bad = [f for f in FLOAT_FIELDS if f in dtype.names and dtype[f] != np.dtype("<f4")]
    if bad:
        raise PlyError(path, f"properties {bad} must be float32")
    expected = offset + count * dtype.itemsize
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "trailing bytes"
        raise PlyError(path, f"{what}: {count} vertices need {expected} bytes, the file has {len(data)}")
    rows = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    values = np.stack([rows[f] for f in FLOAT_FIELDS if not f.startswith("n")], axis=1)
    if not np.isfinite(values).all():
        raise PlyError(path, f"{int((~np.isfinite(values)).any(axis=1).sum())} vertices hold NaN or infinity")
    means = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
    colors = 0.5 + SH_C0 * np.stack([rows[f"f_dc_{i}"] for i in range(3)], axis=1)
    log_scales = np.stack([rows[f"scale_{i}"] for i in range(3)], axis=1)
    quats = np.stack([rows[f"rot_{i}"] for i in range(4)], axis=1)
    if (np.linalg.norm(quats, axis=1) < 1e-8).any():
        raise PlyError(path, "a rotation quaternion is zero")
    if isotropic is None:
        isotropic = bool(np.all(log_scales == log_scales[:, :1]))
    if isotropic:
        log_scales = log_scales[:, :1]
    ids = rows["keyframe_id"].astype(np.int64) if "keyframe_id" in dtype.names else np.zeros(count, np.int64)
    tensors = [torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).requires_grad_(True)
               for a in (means, log_scales, quats, colors, rows["opacity"])]
    return GaussianMap(*tensors, torch.from_numpy(ids))
