"""A client of `actor serve-policy` (lunar_grasp.v1.Policy): a robot's RGB-D frame, camera and
joint state in, the trained policy's action out. Needs grpcio, protobuf and numpy, and the stubs
generate.sh writes into ./generated.

    client = PolicyClient("127.0.0.1:50061", token=open("robot.token").read().strip())
    reply = client.act("arm-1", depth_mm, intrinsics=(fx, fy, cx, cy),
                       camera_pose=(x, y, z, qx, qy, qz, qw), joints=q, gripper_closed=False,
                       color=rgb)
    reply.action.goal_x, reply.action.yaw, reply.action.gripper

Conventions (docs/wire.md): base frame = the arm's base link; the camera pose is its optical
frame (z forward, x right, y down) in the base frame; intrinsics in OpenCV's convention.
"""

import os
import sys

import grpc
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "generated"))
from v1 import policy_pb2, policy_pb2_grpc  # noqa: E402

__all__ = ["PolicyClient", "policy_pb2"]


class PolicyClient:
    """One channel to the policy server. `token`: the robot role's bearer token (none: a server
    without tokens, loopback only)."""

    def __init__(self, address, token=None, timeout_s=10.0):
        self._channel = grpc.insecure_channel(
            address,
            options=[("grpc.max_send_message_length", 256 << 20)],
        )
        self._stub = policy_pb2_grpc.PolicyStub(self._channel)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self._timeout = timeout_s

    def close(self):
        self._channel.close()

    def describe(self):
        return self._stub.Describe(
            policy_pb2.DescribeRequest(), metadata=self._metadata, timeout=self._timeout
        )

    def reset(self, session):
        return self._stub.Reset(
            policy_pb2.ResetRequest(session_id=session),
            metadata=self._metadata,
            timeout=self._timeout,
        ).existed

    def act(self, session, depth, intrinsics, camera_pose, joints, gripper_closed, color=None):
        """`depth`: (H, W) uint16 millimetres or float32 metres (0 / NaN: no return); `color`:
        (H, W, 3) uint8 or float32 in [0, 1], registered to the depth image; `intrinsics`:
        (fx, fy, cx, cy); `camera_pose`: (x, y, z, qx, qy, qz, qw); `joints`: 7 angles (rad)."""
        return self._stub.Act(
            act_request(session, depth, intrinsics, camera_pose, joints, gripper_closed, color),
            metadata=self._metadata,
            timeout=self._timeout,
        )


def act_request(session, depth, intrinsics, camera_pose, joints, gripper_closed, color=None):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: shape {depth.shape}, expected (height, width)")
    h, w = depth.shape
    if depth.dtype == np.uint16:
        image = policy_pb2.DepthImage(width=w, height=h, u16_mm=depth.astype("<u2").tobytes())
    elif depth.dtype == np.float32:
        image = policy_pb2.DepthImage(width=w, height=h, f32_m=depth.astype("<f4").tobytes())
    else:
        raise ValueError(f"depth: dtype {depth.dtype}, expected uint16 (mm) or float32 (m)")
    request = policy_pb2.ActRequest(
        session_id=session,
        depth=image,
        intrinsics=policy_pb2.CameraIntrinsics(**dict(zip(("fx", "fy", "cx", "cy"), map(float, intrinsics)))),
        camera_pose=policy_pb2.Pose(
            **dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), map(float, camera_pose)))
        ),
        joint_positions=[float(q) for q in joints],
        gripper=policy_pb2.GRIPPER_STATE_CLOSED if gripper_closed else policy_pb2.GRIPPER_STATE_OPEN,
    )
    if color is not None:
        color = np.asarray(color)
        if color.shape != (h, w, 3):
            raise ValueError(f"color: shape {color.shape}, expected {(h, w, 3)}")
        if color.dtype == np.uint8:
            request.color.CopyFrom(policy_pb2.ColorImage(width=w, height=h, rgb8=color.tobytes()))
        elif color.dtype == np.float32:
            request.color.CopyFrom(
                policy_pb2.ColorImage(width=w, height=h, rgb_f32=color.astype("<f4").tobytes())
            )
        else:
            raise ValueError(f"color: dtype {color.dtype}, expected uint8 or float32")
    return request
