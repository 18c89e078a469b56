"""Session format v1: round trip, every rejected bad input with its message, and crash atomicity."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from numpy.typing import NDArray

from pipeline.errors import SessionFormatError
from pipeline.session_format import SessionWriter, ViewCapture, read_session, validate_session
from tests.session_fixtures import SCALE_MM, make_session, plane_view

SAMPLE_1_0 = Path(__file__).resolve().parent / "data" / "sample-session"  # written by format 1.0
RESCAN_OFFSET_MM = 486.0


def edit_manifest(root: Path, change: Callable[[dict[str, Any]], None]) -> None:
    m = json.loads((root / "session.json").read_text())
    change(m)
    (root / "session.json").write_text(json.dumps(m))


def expect_error(root: Path, fragment: str) -> None:
    with pytest.raises(SessionFormatError) as info:
        read_session(root)
    assert fragment in str(info.value), str(info.value)


def test_round_trip(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    s = read_session(root)
    assert [v.name for v in s.accepted_views()] == ["right45", "front", "left45"]
    assert s.manifest["devices"]["turntable"].startswith("Grbl 1.1h")
    for i, v in enumerate(s.accepted_views()):
        cap = plane_view(v.name, v.planned_angle_deg, i)
        assert np.array_equal(s.load_range_counts(v), cap.range_counts)
        assert np.array_equal(s.load_rgb(v), cap.rgb)
        mm = s.load_range_mm(v)
        valid = cap.range_counts > 0
        assert np.isnan(mm[~valid]).all() and not np.isnan(mm[valid]).any()
        np.testing.assert_array_equal(mm[valid], np.float32(488.0 + SCALE_MM * cap.range_counts[valid]))
        assert v.landmarks == {"nose_tip": (200.0, 190.5), "chin": (201.0, 330.0)}
        assert v.landmark_source == "operator"
        assert v.measured_angle_deg == pytest.approx(v.planned_angle_deg + 0.002)
    assert s.calibration.axis_point_mm == (0.0, 0.0, 1000.0)


def rescan_counts(cap: ViewCapture) -> NDArray[np.uint16]:
    """A re-scan of ``cap``'s plane: the same depths at RESCAN_OFFSET_MM, ±2 counts of noise, another missing disc."""
    rng = np.random.default_rng(99)
    v, u = np.mgrid[0:200, 0:200]
    shift = (cap.range_offset_mm - RESCAN_OFFSET_MM) / SCALE_MM
    counts = np.where(cap.range_counts > 0, cap.range_counts + shift + rng.integers(-2, 3, (200, 200)), 0)
    counts[(u - 150) ** 2 + (v - 40) ** 2 < 64] = 0
    return counts.astype(np.uint16)


def with_rescan(cap: ViewCapture) -> ViewCapture:
    cap.rescan_counts, cap.rescan_offset_mm = rescan_counts(cap), RESCAN_OFFSET_MM  # scale: the primary's
    return cap


def rescan_session(root: Path) -> Path:
    """right45-1 without a re-scan, front-1 (views[1]) with one."""
    make_session(root, views=1)
    with SessionWriter.open(root) as w:
        w.add_view(with_rescan(plane_view("front", 0.0, 1)))
    return root


def test_rescan_round_trip(tmp_path: Path) -> None:
    root = rescan_session(tmp_path / "s")
    s = read_session(root)
    assert s.manifest["format_version"] == "1.1"
    plain, v = s.view("right45-1"), s.view("front-1")
    assert "rescan" not in s.manifest["views"][0] and "views/right45-1/rescan.png" not in s.manifest["files"]
    assert (plain.rescan_file, plain.rescan_shape, plain.rescan_scale_mm, plain.rescan_offset_mm) == (None,) * 4
    assert s.load_rescan_mm(plain) is None
    assert s.manifest["views"][1]["rescan"] == {
        "file": "views/front-1/rescan.png", "width": 200, "height": 200, "sample": "uint16",
        "scale_mm": SCALE_MM, "offset_mm": RESCAN_OFFSET_MM, "missing_value": 0}
    assert v.rescan_file in s.manifest["files"]
    assert (v.rescan_shape, v.rescan_scale_mm, v.rescan_offset_mm) == ((200, 200), SCALE_MM, RESCAN_OFFSET_MM)
    cap = with_rescan(plane_view("front", 0.0, 1))
    assert cap.rescan_counts is not None
    stored = cv2.imread(str(s.path(v.rescan_file)), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and np.array_equal(stored, cap.rescan_counts)  # lossless, sample for sample
    mm = s.load_rescan_mm(v)
    assert mm is not None and mm.dtype == np.float32 and mm.shape == (200, 200)
    valid = cap.rescan_counts > 0
    assert np.isnan(mm[~valid]).all() and not np.isnan(mm[valid]).any()
    np.testing.assert_array_equal(mm[valid], np.float32(RESCAN_OFFSET_MM + SCALE_MM * cap.rescan_counts[valid]))
    both = valid & (cap.range_counts > 0)
    assert np.abs(mm - s.load_range_mm(v))[both].max() <= 2 * SCALE_MM + 1e-4  # the same plane, ±2 counts
    assert np.array_equal(s.load_range_counts(v), cap.range_counts)


def test_format_1_0_session_reads_and_a_rescan_added_on_resume_makes_it_1_1(tmp_path: Path) -> None:
    s = read_session(SAMPLE_1_0)
    assert s.manifest["format_version"] == "1.0" and len(s.views) == 3
    for v in s.views:
        assert (v.rescan_file, v.rescan_shape, v.rescan_scale_mm, v.rescan_offset_mm) == (None,) * 4
        assert s.load_rescan_mm(v) is None and s.load_range_mm(v).shape == (200, 200)
    root = shutil.copytree(SAMPLE_1_0, tmp_path / "s")
    with SessionWriter.open(root) as w:
        w.add_view(dataclasses.replace(plane_view("front", 0.0, 5), status="rejected"))
        assert w.manifest["format_version"] == "1.0"  # nothing of 1.1 in it yet
        w.add_view(dataclasses.replace(with_rescan(plane_view("front", 0.0, 6)), status="rejected"))
    s = read_session(root)
    assert s.manifest["format_version"] == "1.1"
    assert s.load_rescan_mm(s.view("front-2")) is None and s.load_rescan_mm(s.view("front-3")) is not None


def test_attachments_provenance_and_unknown_fields_survive_rewrite(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=1)
    edit_manifest(root, lambda m: m.update(vendor_extension={"kept": True}))
    edit_manifest(root, lambda m: m["views"][0].update(x_custom=[1, 2]))
    with SessionWriter.open(root) as w:
        w.add_attachment("truth/front.npz", b"truth-bytes", kind="simulator-truth")
        w.add_provenance("merge", {"voxel_mm": 0.5}, {"views/front-1/range.png": "0" * 64}, ["out/face.ply"])
        w.set_view_status("right45-1", "rejected", "the subject moved 4 mm during the scan")
        w.mark_complete()
    s = read_session(root)
    assert s.manifest["vendor_extension"] == {"kept": True}
    assert s.manifest["views"][0]["x_custom"] == [1, 2]
    assert s.attachments("simulator-truth") == ["truth/front.npz"]
    assert s.path("truth/front.npz").read_bytes() == b"truth-bytes"
    assert s.manifest["provenance"][0]["stage"] == "merge"
    assert s.views[0].status == "rejected" and "moved 4 mm" in s.views[0].reason
    assert s.accepted_views() == [] and s.manifest["state"] == "complete"


def test_retake_gets_next_attempt_and_only_one_accepted(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=2)
    with SessionWriter.open(root) as w:
        with pytest.raises(SessionFormatError, match="already has an accepted attempt"):
            w.add_view(plane_view("front", 0.0, 9))
        w.set_view_status("front-1", "retaken", "largest hole 900 mm² is above 400 mm²")
        assert w.add_view(plane_view("front", 0.0, 9)) == "front-2"
    s = read_session(root)
    assert [v.id for v in s.accepted_views()] == ["right45-1", "front-2"]


def test_second_writer_is_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=1)
    with SessionWriter.open(root), pytest.raises(SessionFormatError, match="another station process"):
        SessionWriter.open(root)


def test_create_refuses_existing_session(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=1)
    with pytest.raises(SessionFormatError, match="already holds a session"):
        make_session(root)


# ---------------------------------------------------------------------------- bad input, one message each

def test_missing_manifest(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    expect_error(tmp_path / "empty", "session.json is missing")


def test_manifest_not_json(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=1)
    (root / "session.json").write_text("{not json")
    expect_error(root, "session.json is not valid JSON")


def test_missing_file_is_named(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    (root / "views/front-1/rgb.png").unlink()
    expect_error(root, "files: views/front-1/rgb.png is missing")


def test_wrong_checksum_is_named(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    p = root / "views/left45-1/range.png"
    data = bytearray(p.read_bytes())
    data[-20] ^= 0xFF
    p.write_bytes(bytes(data))
    expect_error(root, "views/left45-1/range.png has a wrong sha256 checksum")


def test_truncated_file_is_named(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    p = root / "views/front-1/range.png"
    p.write_bytes(p.read_bytes()[:100])
    expect_error(root, "views/front-1/range.png is 100 bytes but the manifest says")


def test_field_out_of_range_is_named(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][1].update(planned_angle_deg=400))
    expect_error(root, "views[1].planned_angle_deg: 400 is greater than the maximum of 360")


def test_unknown_status_is_named(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][0].update(status="maybe"))
    expect_error(root, "views[0].status: 'maybe' is not one of")


def test_newer_major_version_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m.update(format_version="2.0"))
    expect_error(root, "session format 2.0 is newer than this station reads (1.x); upgrade facescan-station")


def test_newer_minor_version_accepted(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m.update(format_version="1.7"))
    assert read_session(root).manifest["format_version"] == "1.7"


@pytest.mark.parametrize("bad", ["../outside.png", "views/../../outside.png"])
def test_path_traversal_refused(tmp_path: Path, bad: str) -> None:
    root = make_session(tmp_path / "s")

    def change(m: dict[str, Any]) -> None:
        m["files"][bad] = m["files"].pop("views/front-1/rgb.png")
        m["views"][1]["rgb"]["file"] = bad
    edit_manifest(root, change)
    expect_error(root, f"file name {bad!r} leaves the session")


def test_absolute_path_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["files"].update({"/etc/passwd": {"size": 1, "sha256": "0" * 64}}))
    expect_error(root, "'/etc/passwd' is absolute")


def test_symlink_out_of_session_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    outside = tmp_path / "outside.png"
    target = root / "views/front-1/rgb.png"
    outside.write_bytes(target.read_bytes())
    target.unlink()
    target.symlink_to(outside)
    expect_error(root, "'views/front-1/rgb.png' is a symlink that points outside the session")


def test_absurd_dimensions_refused_before_allocation(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][0]["range"].update(width=100000, height=100000))
    expect_error(root, "views[0].range.height: 100000 is greater than the maximum of 2048")


def test_png_header_disagreeing_with_manifest_refused_before_decoding(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    s = read_session(root)
    v = s.accepted_views()[0]
    p = root / v.rgb_file
    data = bytearray(p.read_bytes())
    data[16:24] = (60000).to_bytes(4, "big") + (60000).to_bytes(4, "big")  # IHDR claims 60000×60000
    p.write_bytes(bytes(data))
    with pytest.raises(SessionFormatError, match="is 60000x60000 pixels but the manifest says 400x400"):
        read_session(root, verify=False).load_rgb(v)


def test_rgb_must_be_registered_to_range(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][2]["rgb"].update(width=640))
    expect_error(root, "rgb is 640x400 but must be twice the range size (400x400)")


def test_landmark_outside_image_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][0]["landmarks"]["points"].update(chin=[450.0, 10.0]))
    expect_error(root, "landmark chin at (450, 10) is outside the 400x400 RGB image")


def test_two_accepted_views_of_one_name_refused(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s")
    edit_manifest(root, lambda m: m["views"][2].update(name="front"))
    expect_error(root, "a second accepted view named 'front'")


def _drop_rescan_file_entry(m: dict[str, Any]) -> None:
    del m["files"]["views/front-1/rescan.png"]


def _point_rescan_at_other_view(m: dict[str, Any]) -> None:
    m["views"][1]["rescan"]["file"] = "views/right45-1/range.png"


@pytest.mark.parametrize(("change", "message"), [
    (_drop_rescan_file_entry, "views[1] (front-1): rescan file views/front-1/rescan.png is not listed in files"),
    (lambda m: m["views"][1]["rescan"].update(width=100),
     "views[1] (front-1): rescan is 100x200 but must be the range size (200x200)"),
    (_point_rescan_at_other_view,
     "views[1] (front-1): rescan file views/right45-1/range.png is outside the view folder views/front-1"),
    (lambda m: m["views"][1]["rescan"].pop("scale_mm"), "views[1].rescan: 'scale_mm' is a required property"),
])
def test_bad_rescan_record_is_named(tmp_path: Path, change: Callable[[dict[str, Any]], None], message: str) -> None:
    root = rescan_session(tmp_path / "s")
    edit_manifest(root, change)
    expect_error(root, message)


@pytest.mark.parametrize("bad", [np.zeros((200, 200), np.float32), np.zeros((100, 200), np.uint16),
                                 np.zeros((200, 200, 1), np.uint16)])
def test_writer_rejects_bad_rescan(tmp_path: Path, bad: NDArray[Any]) -> None:
    root = make_session(tmp_path / "s", views=0)
    cap = plane_view("front", 0.0, 1)
    cap.rescan_counts = bad
    with SessionWriter.open(root) as w, pytest.raises(
            SessionFormatError, match=r"^view front: rescan must be uint16 \(200, 200\) like the range, got"):
        w.add_view(cap)
    assert read_session(root).views == [] and not any((root / "views").iterdir())


def test_writer_rejects_bad_arrays(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=0)
    cap = plane_view("front", 0.0, 1)
    cap.rgb = cap.rgb[:300]
    with SessionWriter.open(root) as w, pytest.raises(SessionFormatError, match=r"rgb must be uint8 \(400, 400, 3\)"):
        w.add_view(cap)
    assert read_session(root).views == []


def test_unlisted_view_folder_is_ignored_with_warning(tmp_path: Path) -> None:
    root = make_session(tmp_path / "s", views=1)
    (root / "views/front-1").mkdir()
    report = validate_session(root)
    assert report.ok
    assert any("views/front-1 is not listed in the manifest" in w for w in report.warnings)
    with SessionWriter.open(root) as w:
        assert w.add_view(plane_view("front", 0.0, 3)) == "front-2"


# ---------------------------------------------------------------------------- atomicity under SIGKILL

WRITER = """
import sys
from pathlib import Path
from pipeline.session_format import SessionWriter
from tests.session_fixtures import make_session, plane_view
root = Path(sys.argv[1])
if not (root / "session.json").exists():
    make_session(root, views=0)
w = SessionWriter.open(root)
for v in w.session().accepted_views():  # killed before the status update last time
    w.set_view_status(v.id, "retaken", "interrupted")
i = 0
while True:
    i += 1
    name = "front"
    vid = w.add_view(plane_view(name, 0.0, i))
    w.set_landmarks(vid, {"nose_tip": (10.0 + i, 20.0)}, "operator")
    w.set_view_status(vid, "retaken", f"attempt {i}")
"""


def test_sigkill_at_random_moments_leaves_a_consistent_session(tmp_path: Path) -> None:
    root = tmp_path / "s"
    rng = random.Random(1234)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    listed_before = 0
    kills = 0
    for _ in range(15):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(root)], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(rng.uniform(0.3, 1.2))
        if proc.poll() is not None:
            pytest.fail(f"writer exited early: {proc.stderr.read().decode() if proc.stderr else ''}")
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        kills += 1
        if not (root / "session.json").exists():
            continue
        s = read_session(root)  # every listed file is present with a matching checksum
        for v in s.views:
            assert s.load_range_counts(v).shape == (200, 200)
            assert s.load_rgb(v).shape == (400, 400, 3)
        assert len(s.views) >= listed_before, "a view that was listed disappeared"
        listed_before = len(s.views)
    assert kills == 15 and listed_before > 0
