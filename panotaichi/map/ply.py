"""map.ply in the 3D Gaussian Splatting layout (FORMATS.md), plus PanoSLAM's semantic values.

Standard properties, as splat viewers read them: x y z, f_dc_0..2 (SH degree-0 coefficients,
rgb = 0.5 + C0 * f_dc), opacity (logit), scale_0..2 (log, all three equal: the Gaussians are
isotropic), rot_0..3 (unit quaternion w x y z, identity). Extra properties that viewers ignore:
sem_0..2 (embedding), sem_scale (log semantic radius), sem_opacity (logit). Binary little endian.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from panotaichi.atomic import replacing
from panotaichi.errors import InputError
from panotaichi.map.gaussians import GaussianMap

SH_C0 = 0.28209479177387814
_STANDARD = [
    "x",
    "y",
    "z",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
]
_SEMANTIC = ["sem_0", "sem_1", "sem_2", "sem_scale", "sem_opacity"]
_NUMPY = {
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
    "uchar": "u1",
    "uint8": "u1",
    "char": "i1",
    "int8": "i1",
    "ushort": "u2",
    "uint16": "u2",
    "short": "i2",
    "int16": "i2",
    "uint": "u4",
    "uint32": "u4",
    "int": "i4",
    "int32": "i4",
}


def save_ply(gmap: GaussianMap, path) -> None:
    """Write the map's first n Gaussians to `path` (see the module docstring)."""
    d = gmap.state_dict()["fields"]
    n = d["means"].shape[0]
    cols = {
        "x": d["means"][:, 0],
        "y": d["means"][:, 1],
        "z": d["means"][:, 2],
        **{f"f_dc_{i}": (d["colors"][:, i] - 0.5) / SH_C0 for i in range(3)},
        "opacity": d["opacity_logit"][:, 0],
        **{f"scale_{i}": d["log_radius"][:, 0] for i in range(3)},
        "rot_0": torch.ones(n),
        "rot_1": torch.zeros(n),
        "rot_2": torch.zeros(n),
        "rot_3": torch.zeros(n),
        **{f"sem_{i}": d["sem"][:, i] for i in range(3)},
        "sem_scale": d["sem_log_radius"][:, 0],
        "sem_opacity": d["sem_opacity_logit"][:, 0],
    }
    names = _STANDARD + _SEMANTIC
    table = np.empty(n, dtype=[(k, "<f4") for k in names])
    for k in names:
        table[k] = cols[k].numpy()
    header = "ply\nformat binary_little_endian 1.0\ncomment panotaichi Gaussian map\n"
    header += f"element vertex {n}\n" + "".join(f"property float {k}\n" for k in names) + "end_header\n"
    with replacing(path) as tmp, open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(table.tobytes())


def _read_table(path: Path) -> np.ndarray:
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise InputError("not a PLY file", path)
        fmt, count, props, element = None, None, [], None
        while True:
            line = f.readline()
            if not line:
                raise InputError("PLY header has no end_header", path)
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                if element == "vertex":
                    count = int(words[2])
                elif count is None:
                    raise InputError(f"PLY element {element!r} before 'vertex' is not supported", path)
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list" or words[1] not in _NUMPY:
                    raise InputError(f"unsupported vertex property {' '.join(words[1:])!r}", path)
                props.append((words[2], "<" + _NUMPY[words[1]]))
        if fmt != "binary_little_endian" or count is None:
            raise InputError("expected a binary_little_endian PLY with a vertex element", path)
        dtype = np.dtype(props)
        data = f.read(count * dtype.itemsize)
    if len(data) < count * dtype.itemsize:
        raise InputError(f"truncated: {count} vertices announced, {len(data) // dtype.itemsize} present", path)
    return np.frombuffer(data, dtype=dtype, count=count)


def load_ply(path, max_gaussians: int | None = None, device: str = "cpu"):
    """Read a map.ply (ours or any 3DGS PLY: anisotropic scales become their mean in log space,
    missing semantic values copy the optical ones) into a new GaussianMap."""
    path = Path(path)
    if not path.is_file():
        raise InputError("map file not found", path)
    t = _read_table(path)
    missing = [k for k in _STANDARD if k not in t.dtype.names and not k.startswith("rot_")]
    if missing:
        raise InputError(f"not a Gaussian-splat PLY: missing {', '.join(missing)}", path)

    def col(*names):  # (N,k) float32 tensor of the named properties
        return torch.from_numpy(np.stack([t[k].astype(np.float32) for k in names], 1))

    log_radius = col("scale_0", "scale_1", "scale_2").mean(1, keepdim=True)
    fields = {
        "means": col("x", "y", "z"),
        "colors": col("f_dc_0", "f_dc_1", "f_dc_2") * SH_C0 + 0.5,
        "log_radius": log_radius,
        "opacity_logit": col("opacity"),
    }
    has_sem = all(k in t.dtype.names for k in _SEMANTIC)
    fields["sem"] = col("sem_0", "sem_1", "sem_2") if has_sem else fields["colors"].clone()
    fields["sem_log_radius"] = col("sem_scale") if has_sem else log_radius.clone()
    fields["sem_opacity_logit"] = col("sem_opacity") if has_sem else fields["opacity_logit"].clone()
    if not all(torch.isfinite(v).all() for v in fields.values()):
        raise InputError("map holds non-finite values", path)
    n = len(t)
    gmap = GaussianMap(max_gaussians=max(n, max_gaussians or n, 1), device=device, initial_capacity=max(n, 1))
    gmap.add_raw(fields)
    return gmap
