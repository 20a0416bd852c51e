"""COCO panoptic folders: id encoding, writer/reader round trip, and the errors a user can meet."""

import json

import cv2
import numpy as np
import pytest

from panotaichi.errors import InputError
from panotaichi.io.labels import PanopticFolder, PanopticWriter, decode_ids, encode_ids
from panotaichi.types import Category, Segment

CATS = {1: Category(1, "wall", False, (200, 200, 200)), 7: Category(7, "chair", True, (255, 0, 0))}


def test_id_encoding_roundtrip():
    ids = np.array([[0, 1, 255], [256, 65536, (1 << 24) - 1]])
    assert np.array_equal(decode_ids(encode_ids(ids)), ids)


def _write(tmp_path):
    ids = np.zeros((6, 8), np.int32)
    ids[:3] = 1
    ids[4:, 2:5] = 300
    w = PanopticWriter(tmp_path / "lab", CATS)
    w.write("frame000000", ids, {1: Segment(1, 1), 300: Segment(300, 7, score=0.9)})
    w.close()
    return ids


def test_writer_reader_roundtrip(tmp_path):
    ids = _write(tmp_path)
    folder = PanopticFolder(tmp_path / "lab")
    lab = folder.load("frame000000")
    assert np.array_equal(lab.ids, ids)
    assert lab.segments[300].category_id == 7 and lab.segments[300].score == pytest.approx(0.9)
    sem = lab.semantic()
    assert sem[0, 0] == 1 and sem[5, 3] == 7 and sem[5, 0] == -1
    ann = json.loads((tmp_path / "lab" / "panoptic.json").read_text())["annotations"][0]
    seg = {s["id"]: s for s in ann["segments_info"]}
    assert seg[300]["area"] == 6 and seg[300]["bbox"] == [2, 4, 3, 2]


def test_ids_missing_from_json_are_named(tmp_path):
    ids = _write(tmp_path)
    ids[0, 0] = 42
    cv2.imwrite(str(tmp_path / "lab" / "frame000000.png"), encode_ids(ids)[..., ::-1])
    with pytest.raises(InputError, match=r"frame000000.png.*\[42\].*not in panoptic.json"):
        PanopticFolder(tmp_path / "lab").load("frame000000")


def test_corrupt_png_and_bad_json_are_named(tmp_path):
    _write(tmp_path)
    (tmp_path / "lab" / "frame000000.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="frame000000.png: label image does not decode"):
        PanopticFolder(tmp_path / "lab").load("frame000000")
    (tmp_path / "lab" / "panoptic.json").write_text("{broken")
    with pytest.raises(InputError, match="panoptic.json: not a COCO panoptic JSON"):
        PanopticFolder(tmp_path / "lab")
