"""Evaluation MCAP logs that Foxglove shows (issue 35 item 4): read back with the mcap library,
every camera, frame and pose message meets the Foxglove JSON schema its channel names, and our
own channels carry typed schemas that their messages meet."""

from __future__ import annotations

import base64
import json
import math

import cv2
import numpy as np
import pytest
from jsonschema import Draft202012Validator, ValidationError
from mcap.reader import make_reader

from schemas.geometry import invert_T, make_T, quat_xyzw_to_matrix
from sim_eval import evaluate
from sim_eval.env import EnvParams
from sim_eval.evaluate import AgentSpec, EvalParams, run_evaluation
from sim_eval.mcap_log import RolloutLog, read_log
from sim_eval.mcap_schemas import FOXGLOVE_DIR

FOXGLOVE_TOPICS = {
    "/camera/rgb": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransforms",
    "/ee_targets": "foxglove.PosesInFrame",
    "/ground_truth/objects/croissant": "foxglove.PoseInFrame",
    "/ground_truth/objects/plate": "foxglove.PoseInFrame",
}
OUR_TOPICS = {
    "/joint_states": "humanego.JointStates",
    "/controller": "humanego.ControllerFlags",
    "/actions": "humanego.Action",
    "/ground_truth/ik_error": "humanego.IKResidual",
    "/outcome": "humanego.Outcome",
}


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    """One real oracle trial of a simulated second (10 cycles), a camera frame every 2 cycles:
    the robot its log was given, its result and, per topic, the schema, channel and messages."""
    robots = []

    def rollout_log(path, robot, **kwargs):
        robots.append(robot)
        return RolloutLog(path, robot, **kwargs)

    params = EvalParams(trials=1, camera_every=2, env=EnvParams(max_episode_s=1.0))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(evaluate, "RolloutLog", rollout_log)
        (result,) = run_evaluation(AgentSpec(), params, tmp_path_factory.mktemp("eval")).trials
    topics = {}
    with open(result.mcap, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            entry = topics.setdefault(channel.topic, (schema, channel, []))
            entry[2].append(json.loads(message.data))
    (robot,) = robots
    return robot, result, topics


def test_camera_frame_and_pose_channels_name_foxglove_schemas_and_every_message_meets_them(trial):
    _, result, topics = trial
    assert FOXGLOVE_TOPICS.items() <= {t: s.name for t, (s, _, _) in topics.items()}.items()
    for topic, name in FOXGLOVE_TOPICS.items():
        schema, channel, messages = topics[topic]
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        stored = json.loads(schema.data)
        # The published schema, unchanged: Foxglove recognises it by name and shape.
        published = json.loads(
            (FOXGLOVE_DIR / f"{name.removeprefix('foxglove.')}.json").read_text()
        )
        assert stored == published and stored["title"] == name
        validator = Draft202012Validator(stored)
        for message in messages:
            validator.validate(message)
    assert len(topics["/tf"][2]) == len(topics["/ee_targets"][2]) == result.cycles == 10
    assert len(topics["/camera/rgb"][2]) == len(topics["/camera/calibration"][2]) == 5


def test_camera_frames_are_jpegs_of_the_render_with_the_rig_intrinsics(trial):
    robot, _, topics = trial
    image = topics["/camera/rgb"][2][1]
    assert image["format"] == "jpeg" and image["frame_id"] == "camera"
    assert image["timestamp"]["sec"] * 10**9 + image["timestamp"]["nsec"] > 0
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(image["data"]), np.uint8), 1)
    assert frame.shape == (240, 320, 3) and frame.std() > 5  # a rendered scene, not blank
    calibration = topics["/camera/calibration"][2][1]
    assert (calibration["width"], calibration["height"]) == (320, 240)
    assert calibration["K"] == robot.K.ravel().tolist()
    assert calibration["timestamp"] == image["timestamp"]


def _T(translation: dict, rotation: dict) -> np.ndarray:
    q = np.array([rotation[k] for k in "xyzw"])  # Foxglove's quaternion order
    return make_T(quat_xyzw_to_matrix(q), np.array([translation[k] for k in "xyz"]))


def test_transforms_rebuild_the_rig_and_the_forward_kinematics_tree(trial):
    robot, _, topics = trial
    transforms = topics["/tf"][2][0]["transforms"]
    tree = {(t["parent_frame_id"], t["child_frame_id"]): t for t in transforms}
    assert set(tree) == {
        ("world", "camera"),
        *(("camera", f"{side}_{part}") for side in ("left", "right") for part in ("base", "ee")),
    }
    T_world_cam = _T(tree["world", "camera"]["translation"], tree["world", "camera"]["rotation"])
    np.testing.assert_allclose(T_world_cam, robot.T_world_cam, atol=1e-9)
    right = tree["camera", "right_base"]
    T_cam_base = _T(right["translation"], right["rotation"])
    np.testing.assert_allclose(T_cam_base, invert_T(robot.T_base_cam("right")), atol=1e-9)
    for t in transforms:
        assert math.isclose(sum(v * v for v in t["rotation"].values()), 1.0, abs_tol=1e-9)


def test_our_channels_have_typed_schemas_that_their_messages_meet(trial):
    _, result, topics = trial
    for topic, name in OUR_TOPICS.items():
        schema, channel, messages = topics[topic]
        assert schema.name == name and schema.encoding == "jsonschema"
        assert channel.message_encoding == "json"
        stored = json.loads(schema.data)
        Draft202012Validator.check_schema(stored)
        assert stored["title"] == name and set(stored["required"]) == set(stored["properties"])
        validator = Draft202012Validator(stored)
        for message in messages:
            validator.validate(message)
    (outcome,) = topics["/outcome"][2]
    assert outcome["success"] is result.success is False and outcome["failure_mode"]
    # Typed, not `{"type": "object"}`: a sixth arm joint missing fails.
    joints = topics["/joint_states"][2][0]
    with pytest.raises(ValidationError):
        Draft202012Validator(json.loads(topics["/joint_states"][0].data)).validate(
            {**joints, "q": [row[:5] for row in joints["q"]]}
        )


def test_rollout_log_writes_poses_as_xyzw_quaternions_on_the_log_clock(trial, tmp_path):
    robot = trial[0]
    path = tmp_path / "trial.mcap"
    quarter_turn_z = make_T(
        np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [1, 2, 3]
    )
    with RolloutLog(path, robot, camera_every=2) as log:
        for i in range(4):
            log.cycle(
                0.1 * i, np.zeros((2, 6)), np.ones(2), np.broadcast_to(np.eye(4), (2, 4, 4)),
                np.array([False, i > 1]), np.zeros(2, bool), np.zeros((2, 10)),
                np.zeros((240, 320, 3), np.uint8),
                {"T_ref_objects": {"croissant": quarter_turn_z}, "ik_error_m": np.array([0.0, i]),
                 "T_ref_ee": np.broadcast_to(np.eye(4), (2, 4, 4))},
            )  # fmt: skip
        log.write("/outcome", 0.4, {"success": True, "failure_mode": None, "time_s": 0.4})
    topics = read_log(path)
    assert len(topics["/joint_states"]) == 4 and len(topics["/camera/rgb"]) == 2
    assert topics["/joint_states"][1][0] == 100_000_000
    croissant = topics["/ground_truth/objects/croissant"][1][1]
    assert croissant["timestamp"] == {"sec": 0, "nsec": 100_000_000}
    assert croissant["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 3.0}
    orientation = croissant["pose"]["orientation"]
    assert [orientation[k] for k in "xyzw"] == pytest.approx([0, 0, math.sqrt(0.5), math.sqrt(0.5)])
    assert topics["/ground_truth/ik_error"][2][1]["ik_error_m"] == [0.0, 2.0]
    assert topics["/controller"][3][1]["closed"] == [False, True]
    assert topics["/outcome"][0][1]["success"] is True
