"""robosuite observation -> the request openpi's LIBERO policies expect (openpi's example protocol)."""

from __future__ import annotations

import numpy as np
from PIL import Image


def quat_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), robosuite's order -> axis * angle (3,)."""
    q = np.asarray(quat, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    s = np.sqrt(1.0 - w * w)  # |sin(angle / 2)|
    if np.isclose(s, 0.0):
        return np.zeros(3)  # no rotation: the axis is arbitrary
    return q[:3] * (2.0 * np.arccos(w)) / s


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    """Fit ``img`` [h, w, 3] into size x size keeping its aspect ratio, zero-padding the rest
    (bilinear, like tf.image.resize_with_pad, which openpi's clients replicate with PIL)."""
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    ratio = max(w / size, h / size)
    rh, rw = int(h / ratio), int(w / ratio)
    resized = np.asarray(Image.fromarray(img).resize((rw, rh), resample=Image.BILINEAR))
    out = np.zeros((size, size, img.shape[2]), dtype=resized.dtype)
    top, left = max(0, (size - rh) // 2), max(0, (size - rw) // 2)
    out[top : top + rh, left : left + rw] = resized
    return out


def to_uint8(img: np.ndarray) -> np.ndarray:
    if np.issubdtype(img.dtype, np.floating):
        return (255 * img).astype(np.uint8)
    return img.astype(np.uint8, copy=False)


def camera_image(obs: dict, camera: str, size: int) -> np.ndarray:
    key = f"{camera}_image"
    if key not in obs:
        raise KeyError(f"observation has no frame {key!r}: this step was not rendered")
    # robosuite's OpenGL frames are upside down and mirrored; openpi rotates them by 180 degrees.
    img = np.ascontiguousarray(obs[key][::-1, ::-1])
    return to_uint8(resize_with_pad(img, size))


def robot_state(obs: dict) -> np.ndarray:
    """8-D: end-effector position (3), orientation as axis-angle (3), gripper joint positions (2)."""
    return np.concatenate(
        [obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]]
    )  # float64, as openpi's example sends it


def policy_request(obs: dict, prompt: str, size: int = 224) -> dict:
    """The openpi LIBERO request (without the ``safe/*`` keys the collector adds)."""
    return {
        "observation/image": camera_image(obs, "agentview", size),
        "observation/wrist_image": camera_image(obs, "robot0_eye_in_hand", size),
        "observation/state": robot_state(obs),
        "prompt": str(prompt),
    }
