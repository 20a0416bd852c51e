"""The Gaussian map: PanoSLAM's 13 values per isotropic Gaussian, stored for optimisation.

Stored (raw) -> activated:
  means (N,3)            -> centre in world coordinates
  colors (N,3)           -> RGB, used as is (SplaTAM keeps view-independent colour unconstrained)
  log_radius (N,1)       -> radius = exp(log_radius), metres
  opacity_logit (N,1)    -> opacity = sigmoid(opacity_logit)
  sem (N,3)              -> semantic embedding, used as is
  sem_log_radius (N,1)   -> semantic radius = exp(.)
  sem_opacity_logit (N,1)-> semantic opacity = sigmoid(.)

Every field lives in a capacity buffer that doubles when full, so adding a frame's Gaussians
copies only the new rows. The optimisable tensors are leaf views of the first `n` rows of the
buffers (`param(name)`): an optimiser stepping them writes straight into the map. They are
re-made whenever `n` changes (growth, pruning), so optimisers must be rebuilt after that.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

import torch

from panotaichi.errors import UserError

FIELDS: dict[str, int] = {
    "means": 3,
    "colors": 3,
    "log_radius": 1,
    "opacity_logit": 1,
    "sem": 3,
    "sem_log_radius": 1,
    "sem_opacity_logit": 1,
}
GEOMETRY_FIELDS = ("means", "colors", "log_radius", "opacity_logit")
SEMANTIC_FIELDS = ("sem", "sem_log_radius", "sem_opacity_logit")


class MapSnapshot(NamedTuple):
    """Detached, activated copies of every field (what `render` takes), shapes as in FIELDS."""

    means: torch.Tensor  # (N,3) world
    colors: torch.Tensor  # (N,3)
    radius: torch.Tensor  # (N,)
    opacity: torch.Tensor  # (N,)
    sem: torch.Tensor  # (N,3)
    sem_radius: torch.Tensor  # (N,)
    sem_opacity: torch.Tensor  # (N,)


def logit(p: torch.Tensor) -> torch.Tensor:
    return torch.log(p / (1.0 - p))


class MapFullError(UserError):
    """The map reached `map.max_gaussians`."""


class GaussianMap:
    """Growable store of isotropic semantic Gaussians. Mutate only while holding `lock`."""

    def __init__(
        self, max_gaussians: int = 4_000_000, device: str | torch.device = "cpu", initial_capacity: int = 1024
    ):
        self.max_gaussians = int(max_gaussians)
        self.device = torch.device(device)
        self.lock = threading.RLock()
        self.n = 0
        cap = max(1, min(initial_capacity, self.max_gaussians))
        self._buf = {k: torch.zeros(cap, d, device=self.device) for k, d in FIELDS.items()}
        self._params: dict[str, torch.Tensor] = {}
        self._remake_params()

    @property
    def capacity(self) -> int:
        return self._buf["means"].shape[0]

    def _remake_params(self) -> None:
        # detach() of a slice is a leaf sharing the buffer's storage: optimiser steps land in the map
        self._params = {k: b[: self.n].detach().requires_grad_(True) for k, b in self._buf.items()}

    def param(self, name: str) -> torch.Tensor:
        """The leaf tensor of field `name` (see FIELDS), valid until the next add/prune."""
        return self._params[name]

    def geometry_params(self) -> dict[str, torch.Tensor]:
        """Centre, colour, log-radius, opacity logit: what mapping optimises."""
        return {k: self._params[k] for k in GEOMETRY_FIELDS}

    def semantic_params(self) -> dict[str, torch.Tensor]:
        """Embedding (N,3), semantic log-radius (N,1), semantic opacity logit (N,1): the lifting stage's."""
        return {k: self._params[k] for k in SEMANTIC_FIELDS}

    def activated(self) -> MapSnapshot:
        """The fields as `render` takes them, differentiable w.r.t. the leaf params."""
        p = self._params
        return MapSnapshot(
            means=p["means"],
            colors=p["colors"],
            radius=torch.exp(p["log_radius"][:, 0]),
            opacity=torch.sigmoid(p["opacity_logit"][:, 0]),
            sem=p["sem"],
            sem_radius=torch.exp(p["sem_log_radius"][:, 0]),
            sem_opacity=torch.sigmoid(p["sem_opacity_logit"][:, 0]),
        )

    def snapshot(self) -> MapSnapshot:
        """Detached copies of `activated()`, safe to read while the map keeps changing."""
        with self.lock, torch.no_grad():
            return MapSnapshot(*(t.detach().clone() for t in self.activated()))

    def add(
        self,
        means: torch.Tensor,
        colors: torch.Tensor,
        radius: torch.Tensor,
        opacity: float | torch.Tensor,
        sem: torch.Tensor | None = None,
        sem_radius: torch.Tensor | None = None,
        sem_opacity: float | torch.Tensor | None = None,
    ) -> int:
        """Append Gaussians from activated values: means (M,3), colors (M,3), radius (M,), opacity
        scalar or (M,); semantic values default to the optical ones (PanoSLAM's initialisation).
        Returns M. Raises MapFullError past `max_gaussians`."""
        m = int(means.shape[0])
        if m == 0:
            return 0
        sem = colors if sem is None else sem
        sem_radius = radius if sem_radius is None else sem_radius
        sem_opacity = opacity if sem_opacity is None else sem_opacity

        def column(v, fn):  # scalar or (M,) activated value -> (M,1) stored value
            return fn(torch.as_tensor(v, dtype=torch.float32, device=self.device)).expand(m).reshape(m, 1)

        self.add_raw(
            {
                "means": means,
                "colors": colors,
                "sem": sem,
                "log_radius": column(radius, torch.log),
                "opacity_logit": column(opacity, logit),
                "sem_log_radius": column(sem_radius, torch.log),
                "sem_opacity_logit": column(sem_opacity, logit),
            }
        )
        return m

    def add_raw(self, rows: dict[str, torch.Tensor]) -> None:
        """Append stored (log/logit) values, one (M,d) tensor per field of FIELDS."""
        m = int(rows["means"].shape[0])
        with self.lock:
            if self.n + m > self.max_gaussians:
                raise MapFullError(
                    f"the map would hold {self.n + m} Gaussians, over map.max_gaussians={self.max_gaussians}; "
                    "raise it (--set map.max_gaussians=...) or subsample more (map.init_subsample)"
                )
            if self.n + m > self.capacity:
                cap = self.capacity
                while cap < self.n + m:
                    cap *= 2
                cap = min(cap, self.max_gaussians)
                for k, b in self._buf.items():
                    nb = torch.zeros(cap, b.shape[1], device=self.device)
                    nb[: self.n] = b[: self.n]
                    self._buf[k] = nb
            with torch.no_grad():
                for k, b in self._buf.items():
                    b[self.n : self.n + m] = rows[k].detach().to(self.device, torch.float32).reshape(m, -1)
            self.n += m
            self._remake_params()

    def keep(self, mask: torch.Tensor) -> int:
        """Keep only the Gaussians where mask (N,) bool is True; returns how many were removed."""
        with self.lock, torch.no_grad():
            mask = mask.to(self.device)
            kept = int(mask.sum())
            removed = self.n - kept
            if removed:
                for b in self._buf.values():
                    b[:kept] = b[: self.n][mask]  # the index copy is taken before the write
                self.n = kept
                self._remake_params()
            return removed

    def state_dict(self) -> dict:
        """Stored values of the first n rows, one CPU tensor per field, plus the bound."""
        with self.lock:
            return {
                "max_gaussians": self.max_gaussians,
                "fields": {k: b[: self.n].detach().cpu().clone() for k, b in self._buf.items()},
            }

    def load_state_dict(self, d: dict) -> None:
        """Replace the whole map with a `state_dict()`."""
        with self.lock:
            self.max_gaussians = int(d["max_gaussians"])
            self.n = 0
            self._buf = {k: torch.zeros(1, dim, device=self.device) for k, dim in FIELDS.items()}
            if d["fields"]["means"].shape[0]:
                self.add_raw(d["fields"])
            else:
                self._remake_params()
