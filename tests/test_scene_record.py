"""RUN/scene.json: a resume with another scene or label set is refused; a copy of the scene is not."""

import pytest

from panotaichi.errors import UserError
from panotaichi.io.scene_record import check_resume, mismatch, write_record

RECORD = {
    "layout": "7scenes",
    "frames": 400,
    "first": "frame-000000",
    "last": "frame-000399",
    "names_sha1": "ab",
    "first_depth_sha1": "cd",
    "camera": [585.0, 585.0, 320.0, 240.0],
    "size": [640, 480],
    "path": "/data/kitchen",
    "categories": ["person", "chair"],
}


def test_a_copy_elsewhere_matches_and_content_changes_do_not(tmp_path):
    write_record(tmp_path, RECORD)
    check_resume(tmp_path, {**RECORD, "path": "/elsewhere/kitchen"})
    with pytest.raises(UserError, match="differs from /data/other in first_depth_sha1; resume it"):
        check_resume(tmp_path, {**RECORD, "path": "/data/other", "first_depth_sha1": "ee"})
    with pytest.raises(UserError, match="in categories"):
        check_resume(tmp_path, {**RECORD, "categories": ["person", "chair", "wall"]})
    assert mismatch(None, RECORD) is None  # a run from before scene.json: nothing to compare
    assert "frames" in mismatch(RECORD, {**RECORD, "frames": 300})
