"""The MaskFormer-style panoptic head of PanoSLAM (Eq. 9-10).

Γ, an MLP, lifts each pixel's rendered 3-d semantic embedding S(P) to H dimensions; N learned
region embeddings M (N,H) give the region logits R(P) = Γ(S(P)) Mᵀ (N per pixel, a sigmoid makes
them mask probabilities); a linear classifier on M gives every region K + 1 class logits (the
label set's K categories and no-object). Because M is shared by every view and S(P) comes from
the 3D map, region i is one 3D entity in every frame: its index is the map's instance id.
"""

from __future__ import annotations

import torch
from torch import nn


class PanopticHead(nn.Module):
    def __init__(self, num_classes: int, num_regions: int = 64, hidden: int = 64, embed_dim: int = 3):
        super().__init__()
        self.num_classes = int(num_classes)  # K; logit K is no-object
        self.decoder = nn.Sequential(  # Γ
            nn.Linear(embed_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
        )
        self.regions = nn.Parameter(torch.randn(num_regions, hidden) / hidden**0.5)  # M (N,H)
        self.classifier = nn.Linear(hidden, num_classes + 1)  # C

    @property
    def num_regions(self) -> int:
        return int(self.regions.shape[0])

    def forward(self, sem: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sem (P,3) rendered embeddings -> (mask logits (P,N), class logits (N,K+1))."""
        return self.decoder(sem) @ self.regions.T, self.classifier(self.regions)
