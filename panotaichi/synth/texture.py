"""Procedural surface textures in world coordinates and Lambertian shading, vectorised over pixels.

A surface's albedo mixes two colours by t = 0.5 + noise_amp * smooth noise + pattern_amp *
pattern, where the smooth noise is a sum of a few random plane waves (periods 0.15-1 m) and the
pattern is a checker, stripes or rings in world coordinates. Because it lives in world
coordinates, the same point has the same colour from every view, and every surface carries
gradients for photometric tracking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_WAVES = 4
PATTERNS = ("plain", "checker", "stripes", "rings")


@dataclass
class TextureTable:
    """Texture parameters of P surfaces, stacked so that pixels gather them by surface index.

    base, alt (P,3) colours in [0,1]; pattern (P,) index into PATTERNS; period (P,) metres;
    axis (P,3) unit stripe direction; offset (P,3) metres; waves (P,N_WAVES,3) rad/m;
    phases (P,N_WAVES); noise_amp, pattern_amp (P,).
    """

    base: np.ndarray
    alt: np.ndarray
    pattern: np.ndarray
    period: np.ndarray
    axis: np.ndarray
    offset: np.ndarray
    waves: np.ndarray
    phases: np.ndarray
    noise_amp: np.ndarray
    pattern_amp: np.ndarray

    @staticmethod
    def stack(rows: list["TextureTable"]) -> "TextureTable":
        return TextureTable(**{k: np.concatenate([getattr(r, k) for r in rows]) for k in TextureTable.__annotations__})


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def random_texture(
    rng: np.random.Generator,
    hue: tuple[float, float],
    sat: tuple[float, float],
    val: tuple[float, float],
    pattern: str | None = None,
) -> TextureTable:
    """One surface's texture: a base colour drawn in the HSV box, a contrasting second colour."""
    h = rng.uniform(*hue) % 1.0
    base = _hsv(h, rng.uniform(*sat), rng.uniform(*val))
    alt = _hsv((h + rng.uniform(-0.12, 0.12)) % 1.0, rng.uniform(*sat), rng.uniform(*val) * rng.uniform(0.45, 0.8))
    kind = PATTERNS.index(pattern) if pattern else int(rng.integers(len(PATTERNS)))
    axis = rng.normal(size=3)
    freq = 2 * np.pi / rng.uniform(0.15, 1.0, size=N_WAVES)
    dirs = rng.normal(size=(N_WAVES, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return TextureTable(
        base=base[None],
        alt=alt[None],
        pattern=np.array([kind]),
        period=np.array([rng.uniform(0.08, 0.4)]),
        axis=(axis / np.linalg.norm(axis))[None],
        offset=rng.uniform(0, 1, size=(1, 3)),
        waves=(dirs * freq[:, None])[None],
        phases=rng.uniform(0, 2 * np.pi, size=(1, N_WAVES)),
        noise_amp=np.array([rng.uniform(0.15, 0.3)]),
        pattern_amp=np.array([rng.uniform(0.2, 0.4)]),
    )


def albedo(tex: TextureTable, surface: np.ndarray, points: np.ndarray) -> np.ndarray:
    """surface (N,) index into tex; points (N,3) world metres -> (N,3) float32 albedo in [0,1].

    Pixels are grouped by surface so that each group evaluates only its own pattern with scalar
    parameters (no per-pixel gathers of the parameter table).
    """
    out = np.empty((len(surface), 3), np.float32)
    order = np.argsort(surface, kind="stable")
    kinds, starts = np.unique(surface[order], return_index=True)
    for s, lo, hi in zip(kinds.tolist(), starts.tolist(), starts[1:].tolist() + [len(order)]):
        idx = order[lo:hi]
        p = points[idx].astype(np.float32)
        w = tex.waves[s].astype(np.float32)  # (K,3)
        noise = np.sin(p[:, 0:1] * w[:, 0] + p[:, 1:2] * w[:, 1] + p[:, 2:3] * w[:, 2] + tex.phases[s]).mean(axis=1)
        q = (p + tex.offset[s].astype(np.float32)) / np.float32(tex.period[s])
        kind = PATTERNS[tex.pattern[s]]
        if kind == "checker":
            pattern = (np.floor(q).sum(axis=1) % 2) * 2 - 1
        elif kind == "stripes":
            pattern = np.tanh(3 * np.sin(2 * np.pi * (q @ tex.axis[s].astype(np.float32))))
        elif kind == "rings":
            pattern = np.sin(2 * np.pi * np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2) + 2 * noise)
        else:
            pattern = 0.0
        t = np.clip(0.5 + tex.noise_amp[s] * noise * 2 + tex.pattern_amp[s] * pattern, 0, 1)[:, None]
        out[idx] = tex.base[s] * (1 - t) + tex.alt[s] * t
    return out


def shade(
    albedo_rgb: np.ndarray, points: np.ndarray, normals: np.ndarray, view: np.ndarray, light: np.ndarray
) -> np.ndarray:
    """Lambertian shading under one point light plus ambient; view-independent, so photometrically
    consistent across frames. albedo_rgb, points, normals, view (N,3); light (3,) -> (N,3) in [0,1]."""
    n = normals.astype(np.float64)
    n = np.where((np.einsum("nc,nc->n", n, view) > 0)[:, None], -n, n)  # face the camera
    to_light = light[None] - points
    dist2 = np.einsum("nc,nc->n", to_light, to_light)
    lambert = np.clip(np.einsum("nc,nc->n", n, to_light) / np.sqrt(dist2 + 1e-12), 0, 1)
    intensity = 0.35 + 0.75 * lambert / (1 + dist2 / 16.0)
    return np.clip(albedo_rgb * intensity[:, None], 0, 1)
