"""The default layout of a run in the Rerun viewer.

Left: the 3D map (Gaussian centres, the camera frustum with its image, the estimated and the
ground-truth trajectories) above the event log. Right: a grid of 2D views, input beside render
(colour, depth, semantic, instance), and below it tabs of time series.
"""

from __future__ import annotations

import rerun.blueprint as rrb

IMG = "world/camera/image"


def default_blueprint(has_labels: bool = True, has_gt: bool = False) -> rrb.Blueprint:
    def view(sub: str, name: str) -> rrb.Spatial2DView:
        return rrb.Spatial2DView(origin=f"{IMG}/{sub}", contents="$origin", name=name)

    images = [
        view("input/rgb", "input colour"),
        view("render/rgb", "rendered colour"),
        view("input/depth", "input depth"),
        view("render/depth", "rendered depth"),
    ]
    if has_labels:
        images += [
            view("input/semantic", "pseudo-label classes"),
            view("render/semantic", "map classes"),
            view("input/instance", "pseudo-label segments"),
            view("render/instance", "map instances"),
        ]
    # Loss and iteration count differ by orders of magnitude: one plot each, or the loss is flat.
    plots = [
        rrb.TimeSeriesView(origin="metrics/tracking/loss", name="tracking loss"),
        rrb.TimeSeriesView(origin="metrics/tracking/iterations", name="tracking iterations"),
        rrb.TimeSeriesView(origin="metrics/quality", name="PSNR / depth L1"),
        rrb.TimeSeriesView(origin="metrics/map", name="Gaussians"),
        rrb.TimeSeriesView(origin="metrics/time", name="ms per stage"),
    ]
    if has_gt:
        plots.append(rrb.TimeSeriesView(origin="metrics/ate", name="ATE so far"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                # The frustum shows the input colour only; the other images live in the 2D grid.
                rrb.Spatial3DView(
                    origin="world",
                    name="map",
                    contents=[
                        "+ world/**",
                        f"- {IMG}/render/**",
                        f"- {IMG}/input/depth",
                        f"- {IMG}/input/semantic",
                        f"- {IMG}/input/instance",
                    ],
                ),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Grid(*images, grid_columns=2),
                rrb.Tabs(*plots),
                row_shares=[3, 1],
            ),
            column_shares=[1, 1],
        ),
        collapse_panels=False,
    )
