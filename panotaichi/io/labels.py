"""COCO panoptic labels: a folder of RGB PNGs (id = R + 256 G + 256^2 B) plus panoptic.json.

`PanopticFolder` reads one (validating each frame against the JSON), `PanopticWriter` writes
one. Both are used for pseudo-labels, ground truth and a run's rendered `panoptic/`.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from panotaichi.atomic import write_bytes
from panotaichi.errors import InputError
from panotaichi.types import Category, PanopticLabels, Segment

JSON_NAME = "panoptic.json"


def decode_ids(rgb: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB -> (H,W) int32 segment ids."""
    rgb = rgb.astype(np.int32)
    return rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2]


def encode_ids(ids: np.ndarray) -> np.ndarray:
    """(H,W) int segment ids in [0, 2^24) -> (H,W,3) uint8 RGB."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= 1 << 24):
        raise ValueError("segment ids must lie in [0, 2^24)")
    return np.stack([ids % 256, (ids // 256) % 256, ids // 65536], axis=-1).astype(np.uint8)


def parse_categories(items: list[dict], where: Path) -> dict[int, Category]:
    try:
        return {
            int(c["id"]): Category(
                int(c["id"]),
                str(c["name"]),
                bool(c.get("isthing", 0)),
                tuple(int(v) for v in c.get("color", (0, 0, 0)))[:3],
            )
            for c in items
        }
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"bad category entry ({e})", where) from None


class PanopticFolder:
    """A folder of COCO panoptic PNGs and its panoptic.json, read frame by frame."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        path = self.folder / JSON_NAME
        if not path.is_file():
            raise InputError(f"labels folder has no {JSON_NAME}", self.folder)
        try:
            data = json.loads(path.read_text())
            self.categories = parse_categories(data["categories"], path)
            self._segments: dict[str, dict[int, Segment]] = {}
            for ann in data["annotations"]:
                stem = Path(ann["file_name"]).stem
                self._segments[stem] = {
                    int(s["id"]): Segment(
                        int(s["id"]),
                        int(s["category_id"]),
                        bool(s.get("iscrowd", 0)),
                        None if s.get("score") is None else float(s["score"]),
                    )
                    for s in ann["segments_info"]
                }
        except InputError:
            raise
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise InputError(f"not a COCO panoptic JSON ({type(e).__name__}: {e})", path) from None
        for stem, segs in self._segments.items():
            for s in segs.values():
                if s.category_id not in self.categories:
                    raise InputError(f"{stem}: segment {s.id} has unknown category_id {s.category_id}", path)

    def has(self, stem: str) -> bool:
        return stem in self._segments and (self.folder / f"{stem}.png").is_file()

    def names(self) -> list[str]:
        return sorted(self._segments)

    def load(self, stem: str) -> PanopticLabels:
        """The labels of frame `stem`; InputError when the PNG is missing, corrupt or disagrees with the JSON."""
        png = self.folder / f"{stem}.png"
        if stem not in self._segments:
            raise InputError(f"no annotation for {stem}.png in {JSON_NAME}", self.folder / JSON_NAME)
        if not png.is_file():
            raise InputError("label image not found", png)
        bgr = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if bgr is None or bgr.ndim != 3 or bgr.shape[2] < 3 or bgr.dtype != np.uint8:
            raise InputError("label image does not decode as an 8-bit RGB PNG", png)
        ids = decode_ids(bgr[..., 2::-1])
        segments = self._segments[stem]
        present = np.unique(ids)
        missing = [int(i) for i in present if i != 0 and i not in segments]
        if missing:
            raise InputError(f"segment ids {missing[:5]} are not in {JSON_NAME}", png)
        return PanopticLabels(ids=ids, segments=segments, categories=self.categories)


def read_written(folder: str | Path) -> tuple[dict, list[dict]]:
    """What an earlier PanopticWriter left in `folder`: panoptic.json's `info` and the annotations
    whose PNG exists ({} and [] for a folder without one); InputError when the JSON is unreadable."""
    path = Path(folder) / JSON_NAME
    if not path.is_file():
        return {}, []
    try:
        data = json.loads(path.read_text())
        anns = [a for a in data["annotations"] if (Path(folder) / a["file_name"]).is_file()]
        return dict(data.get("info") or {}), anns
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise InputError(f"not a COCO panoptic JSON ({type(e).__name__}: {e})", path) from None


class PanopticWriter:
    """Writes a COCO panoptic folder; panoptic.json is rewritten after every `flush_every` frames
    so that a crash leaves a consistent folder of the frames done so far.

    info: panoptic.json's "info" (what made the labels); annotations: frames already in the
    folder to keep (`read_written`), so that an interrupted labelling continues.
    """

    def __init__(
        self,
        folder: str | Path,
        categories: dict[int, Category],
        flush_every: int = 1,
        info: dict | None = None,
        annotations: list[dict] | None = None,
    ):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.categories = categories
        self.flush_every = max(1, flush_every)
        self.info = info
        self._annotations: list[dict] = list(annotations or [])

    def done(self) -> set[str]:
        """Stems of the frames written (or kept) so far."""
        return {Path(a["file_name"]).stem for a in self._annotations}

    def write(self, stem: str, ids: np.ndarray, segments: dict[int, Segment], image_id: int | None = None) -> None:
        """ids (H,W) int; segments: id -> Segment for every non-zero id present."""
        ids = np.asarray(ids)
        if not cv2.imwrite(str(self.folder / f"{stem}.png"), encode_ids(ids)[..., ::-1]):
            raise OSError(f"could not write {self.folder / f'{stem}.png'}")
        infos = []
        present, counts = np.unique(ids, return_counts=True)
        for sid, area in zip(present.tolist(), counts.tolist()):
            if sid == 0:
                continue
            s = segments[sid]
            rows, cols = np.nonzero(ids == sid)
            info = {
                "id": sid,
                "category_id": s.category_id,
                "iscrowd": int(s.iscrowd),
                "area": int(area),
                "bbox": [
                    int(cols.min()),
                    int(rows.min()),
                    int(cols.max() - cols.min() + 1),
                    int(rows.max() - rows.min() + 1),
                ],
            }
            if s.score is not None:
                info["score"] = float(s.score)
            infos.append(info)
        self._annotations = [a for a in self._annotations if Path(a["file_name"]).stem != stem]
        self._annotations.append(
            {"file_name": f"{stem}.png", "image_id": stem if image_id is None else image_id, "segments_info": infos}
        )
        if len(self._annotations) % self.flush_every == 0:
            self.flush()

    def flush(self) -> None:
        data = {
            "categories": [
                {"id": c.id, "name": c.name, "isthing": int(c.isthing), "color": list(c.color)}
                for c in self.categories.values()
            ],
            "annotations": self._annotations,
        }
        if self.info:
            data = {"info": self.info, **data}
        write_bytes(self.folder / JSON_NAME, json.dumps(data).encode())

    def close(self) -> None:
        self.flush()
