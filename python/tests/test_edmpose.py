"""The Python package against the CLI and the library's contracts.

Run after ``pip install ./python pytest numpy`` (``.ci/run`` does), with the CLI built
(``cargo test --release`` builds ``target/release/edmpose``; ``$EDMPOSE_CLI`` overrides).
"""

import json
import math
import os
import subprocess
import threading

import numpy as np
import pytest

import edmpose

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
CLI = os.environ.get("EDMPOSE_CLI", os.path.join(REPO, "target", "release", "edmpose"))


def cli(*args):
    assert os.path.isfile(CLI), f"the CLI is not built at {CLI} (cargo build --release)"
    out = subprocess.run([CLI, *args], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="module")
def frame():
    return edmpose.read_frame(edmpose.example_frame())


@pytest.fixture(scope="module")
def estimator():
    return edmpose.Estimator()


def angle_error_deg(a, b):
    return abs(math.degrees(math.atan2(math.sin(a - b), math.cos(a - b))))


def test_the_package_carries_its_robots():
    assert os.path.isfile(edmpose.default_robot_urdf())
    assert os.path.isfile(edmpose.example_frame())
    assert os.path.isfile(os.path.join(edmpose.assets_dir(), "panda", "LICENSE"))


def test_read_frame_gives_numpy_arrays(frame):
    assert frame["keypoints"].shape == (7, 2) and frame["keypoints"].dtype == np.float64
    assert frame["keypoint_names"][0] == "panda_link0"
    assert frame["intrinsics"].shape == (3, 3) and frame["intrinsics"][2, 2] == 1.0
    assert frame["image_size"] == (640, 480)
    assert frame["mask"].shape == (480, 640) and frame["mask"].dtype == np.bool_
    assert 0 < frame["mask"].sum() < frame["mask"].size
    assert frame["camera_from_base"].shape == (4, 4)
    assert set(frame["joints"]) == {f"panda_joint{i}" for i in range(1, 8)}


def test_same_answer_as_the_cli(frame, estimator):
    ours = estimator.estimate(frame["keypoints"], frame["intrinsics"], mask=frame["mask"])
    theirs = json.loads(cli("estimate", "--frame", edmpose.example_frame(), "--json"))
    assert set(theirs) - {"timing_ms"} <= set(ours)
    for name, v in theirs["joints"].items():
        assert abs(ours["joints"][name] - v) < 1e-9, name
    for name, v in theirs["held_joints"].items():
        assert abs(ours["held_joints"][name] - v) < 1e-9, name
    np.testing.assert_allclose(ours["camera_from_base"], theirs["camera_from_base"], atol=1e-9, rtol=0)
    for name, v in theirs["uncertainty_deg"].items():
        assert abs(ours["uncertainty_deg"][name] - v) < 1e-9, name
    np.testing.assert_allclose(ours["objective"], theirs["objective"], atol=1e-9, rtol=0)
    for key in ["observed_joints", "iterations", "init", "solver", "source", "refined_on", "renders"]:
        assert ours[key] == theirs[key], key
    assert ours["ambiguities"] == theirs["ambiguities"]
    # And it is right: the elbow within a degree of the truth, observed, with a small σ.
    err = angle_error_deg(ours["joints"]["panda_joint4"], frame["joints"]["panda_joint4"])
    assert err < 1.0
    assert "panda_joint4" in ours["observed_joints"]
    assert ours["uncertainty_deg"]["panda_joint4"] < 2.0


def test_keypoints_by_name_and_intrinsics_as_four_numbers(frame):
    est = edmpose.Estimator(iterations=0)
    names = est.keypoint_names
    by_array = est.estimate(frame["keypoints"], frame["intrinsics"], image_size=frame["image_size"])
    k = frame["intrinsics"]
    by_name = est.estimate(
        {n: tuple(frame["keypoints"][i]) for i, n in enumerate(names)},
        (k[0, 0], k[1, 1], k[0, 2], k[1, 2]),
        image_size=frame["image_size"],
    )
    assert by_array["joints"] == by_name["joints"]
    assert by_array["iterations"] == 0 and "renders" not in by_array


def test_missing_keypoints_are_nan_rows_or_absent_names(frame):
    est = edmpose.Estimator(iterations=0)
    kp = frame["keypoints"].copy()
    kp[6] = np.nan  # the hand not detected
    a = est.estimate(kp, frame["intrinsics"], image_size=frame["image_size"])
    names = est.keypoint_names
    b = est.estimate(
        {n: tuple(frame["keypoints"][i]) for i, n in enumerate(names) if n != "panda_hand"},
        frame["intrinsics"],
        image_size=frame["image_size"],
    )
    assert a["joints"] == b["joints"]
    full = est.estimate(frame["keypoints"], frame["intrinsics"], image_size=frame["image_size"])
    assert a["joints"] != full["joints"], "the missing keypoint was used"
    with pytest.raises(ValueError):
        est.estimate(np.full((7, 2), np.nan), frame["intrinsics"], image_size=frame["image_size"])


@pytest.mark.parametrize(
    "change, words",
    [
        (dict(keypoints=np.zeros((7, 3))), "(K, 2)"),
        (dict(keypoints=np.zeros((6, 2))), "6 keypoints"),
        (dict(keypoints="not numbers"), "keypoints"),
        (dict(intrinsics=[np.nan, 600.0, 320.0, 240.0]), "intrinsics"),
        (dict(intrinsics=np.eye(2)), "intrinsics"),
        (dict(intrinsics=[[600.0, 1.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]]), "skew"),
        (dict(mask=np.ones((10, 10), dtype=bool)), "principal point"),
        (dict(mask=np.ones((10, 10), dtype=bool), image_size=(640, 480)), "mask has shape"),
        (dict(mask=np.ones((480, 640), dtype=bool)), "all robot"),
        (dict(mask=np.zeros((480, 640), dtype=np.uint8)), "mask is empty"),
        (dict(mask=np.ones(5)), "mask"),
        (dict(camera_from_base=np.eye(3)), "camera_from_base"),
        (dict(camera_from_base=2.0 * np.eye(4)), "rigid"),
        (dict(image_size=(0, 480)), "image_size"),
    ],
)
def test_bad_input_is_a_value_error_naming_it(frame, change, words):
    est = edmpose.Estimator(iterations=1, renderer="cpu")
    args = dict(keypoints=frame["keypoints"], intrinsics=frame["intrinsics"], mask=frame["mask"])
    args.update(change)
    with pytest.raises(ValueError) as e:
        est.estimate(**args)
    assert words in str(e.value), str(e.value)


def test_library_errors_keep_their_messages(frame):
    est = edmpose.Estimator(iterations=0)
    kp = frame["keypoints"].copy()
    kp[2, 0] = np.inf
    with pytest.raises(ValueError, match="panda_link3"):
        est.estimate(kp, frame["intrinsics"], image_size=frame["image_size"])
    with pytest.raises(ValueError, match="not in the robot's keypoint map"):
        est.estimate({"elbow": (1.0, 2.0)}, frame["intrinsics"], image_size=frame["image_size"])
    with pytest.raises(ValueError, match="renderer"):
        edmpose.Estimator(renderer="vulkan")
    with pytest.raises(ValueError, match="no_such.urdf"):
        edmpose.Estimator(urdf="no_such.urdf")
    with pytest.raises(ValueError, match="iterations"):
        edmpose.Estimator(iterations=-1)
    with pytest.raises(ValueError):
        edmpose.read_frame(os.path.join(REPO, "README.md"))


def test_a_calibrated_camera_is_kept(frame):
    est = edmpose.Estimator(iterations=1, renderer="cpu")
    r = est.estimate(
        frame["keypoints"], frame["intrinsics"], mask=frame["mask"], camera_from_base=frame["camera_from_base"]
    )
    np.testing.assert_allclose(r["camera_from_base"], frame["camera_from_base"], atol=1e-12)
    assert "camera_uncertainty" not in r


def test_tracking_follows_a_generated_sequence(tmp_path):
    seq = tmp_path / "seq"
    cli("synth-sequence", "--like", edmpose.example_frame(), "--out", str(seq), "--frames", "8")
    est = edmpose.Estimator(renderer="cpu")
    sources, errors = [], []
    for i in range(8):
        f = edmpose.read_frame(str(seq / f"{i:06d}.json"))
        r = est.track(f["keypoints"], f["intrinsics"], mask=f["mask"], camera_from_base=f["camera_from_base"])
        sources.append(r["source"])
        errors.append(
            np.mean([angle_error_deg(r["joints"][n], f["joints"][n]) for n in est.joint_names[:6]])
        )
        assert r["iterations"] == (3 if i == 0 else 1)
    assert sources == ["initialized"] + ["tracked"] * 7
    assert max(errors) < 2.0, errors
    est.reset()
    f = edmpose.read_frame(str(seq / "000003.json"))
    r = est.track(f["keypoints"], f["intrinsics"], mask=f["mask"], camera_from_base=f["camera_from_base"])
    assert r["source"] == "initialized"


def test_estimators_run_in_parallel_threads(frame):
    ests = [edmpose.Estimator(iterations=1, renderer="cpu") for _ in range(2)]
    alone = ests[0].estimate(frame["keypoints"], frame["intrinsics"], mask=frame["mask"])
    results = [None, None]

    def work(i):
        results[i] = ests[i].estimate(frame["keypoints"], frame["intrinsics"], mask=frame["mask"])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        assert r["joints"] == alone["joints"]


def test_help_is_useful():
    doc = edmpose.Estimator.__doc__ + edmpose.Estimator.estimate.__doc__
    for word in ["urdf", "iterations", "renderer", "keypoints", "intrinsics", "mask", "camera_from_base"]:
        assert word in doc, word


def test_camera_above_base_rules_out_the_depth_reflection():
    # A clean frame whose keypoints fit the arm's depth reflection best: the camera under the
    # table looking up. The default keeps the camera on the robot's side of its base.
    path = os.path.join(REPO, "tests", "fixtures", "realsense-reflection", "000001.json")
    f = edmpose.read_frame(path)

    def height(est):
        m = np.asarray(est["camera_from_base"])
        return float(-(m[:3, :3].T @ m[:3, 3])[2])

    kw = dict(image_size=f["image_size"])
    above = edmpose.Estimator(iterations=0).estimate(f["keypoints"], f["intrinsics"], **kw)
    below = edmpose.Estimator(iterations=0, camera_above_base=False).estimate(
        f["keypoints"], f["intrinsics"], **kw
    )
    truth = height({"camera_from_base": f["camera_from_base"]})
    assert abs(height(above) - truth) < 0.05
    assert height(below) < -0.5
    err = angle_error_deg(above["joints"]["panda_joint3"], f["joints"]["panda_joint3"])
    assert err < 1.0
