"""edmpose: a robot arm's joint angles and camera pose from one image's keypoints and mask.

The Rust engine (distance-geometric keypoint initializer + render-and-compare refinement),
called with numpy arrays::

    import edmpose
    frame = edmpose.read_frame(edmpose.example_frame())
    est = edmpose.Estimator()                      # the shipped Franka Panda, 3 iterations
    result = est.estimate(frame["keypoints"], frame["intrinsics"], mask=frame["mask"])
    result["joints"]["panda_joint4"]               # radians
    result["uncertainty_deg"]["panda_joint4"]      # 1σ, degrees
    result["camera_from_base"]                     # 4×4 numpy array

The result is a dict with the fields of ``edmpose estimate --json`` (see the project README,
"CLI"): ``joints`` and ``held_joints`` by name, ``camera_from_base`` as a 4×4 array,
``observed_joints``, ``uncertainty_deg``, ``uncertainty_mm``, ``ambiguities``,
``camera_uncertainty`` (unknown camera), ``iterations``, ``objective``, ``iou``, ``renders``,
``stages`` (milliseconds and renders per refinement stage), ``timing_ms`` and ``source``.

Errors: bad input raises ``ValueError`` with a message naming it; the environment (no usable
GPU with ``renderer="gpu"``) and internal failures raise ``RuntimeError``.

Threads: an ``Estimator`` serves one call at a time (a second thread's call waits for the
first); the GIL is released while estimating, so several estimators run in parallel threads.
"""

from __future__ import annotations

import os
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import json

import numpy as np

from . import _edmpose

__all__ = ["Estimator", "read_frame", "assets_dir", "default_robot_urdf", "example_frame"]
__version__ = _edmpose.__version__

ArrayLike = Union[np.ndarray, Sequence[Any]]


def assets_dir() -> str:
    """The folder of shipped robots and the example frame.

    ``$EDMPOSE_ASSETS`` if set, else the ``assets`` folder inside this package (a wheel carries
    it), else the one the engine was built beside (as the ``edmpose`` command finds it).
    """
    env = os.environ.get("EDMPOSE_ASSETS")
    if env:
        return env
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets")
    if os.path.isfile(os.path.join(here, "panda", "panda.urdf")):
        return here
    return _edmpose.assets_dir()


def default_robot_urdf() -> str:
    """The shipped Franka Panda's URDF."""
    return os.path.join(assets_dir(), "panda", "panda.urdf")


def example_frame() -> str:
    """The shipped example DREAM frame (``assets/examples/000000.json``)."""
    return os.path.join(assets_dir(), "examples", "000000.json")


def _intrinsics(intrinsics: ArrayLike) -> Tuple[float, float, float, float]:
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        if k[0, 1] != 0.0 or k[1, 0] != 0.0 or not np.array_equal(k[2], [0.0, 0.0, 1.0]):
            raise ValueError(
                "intrinsics: a 3×3 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] "
                f"(no skew) is expected, got {k.tolist()}"
            )
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    elif k.shape == (4,):
        fx, fy, cx, cy = k
    else:
        raise ValueError(
            f"intrinsics must be a 3×3 matrix or (fx, fy, cx, cy), got shape {k.shape}"
        )
    values = (float(fx), float(fy), float(cx), float(cy))
    if not all(np.isfinite(values)) or values[0] <= 0.0 or values[1] <= 0.0:
        raise ValueError(
            f"intrinsics fx={values[0]} fy={values[1]} cx={values[2]} cy={values[3]}: the "
            "focal lengths must be positive and finite, the principal point finite"
        )
    return values


class Estimator:
    """Joint angles and camera pose of one robot, from keypoints (and a mask).

    Build once, call per image: loading the robot, its regressor and the renderer happens
    here, not per call.

    Args:
        urdf: the robot's URDF (default: the shipped Franka Panda). Its keypoint map
            ``<stem>.keypoints.json`` and regressor ``<stem>.chiral.safetensors`` are found
            beside it.
        iterations: render-and-compare iterations per ``estimate`` (0: the keypoint
            initializer alone; tracking runs one local iteration per frame).
        renderer: ``"auto"`` (wgpu on a hardware GPU, else edmpose's CPU rasterizer),
            ``"gpu"`` or ``"cpu"``.
        keypoints: the keypoint map, if not beside the URDF.
        weights: the regressor's weights, if not beside the URDF.
        camera_above_base: with an unknown camera, keep only camera poses on the robot's
            side of its base's mounting plane (base ``z >= 0``: a robot bolted to a floor,
            table, wall or ceiling); ``False`` for a robot seen from below its base.
    """

    def __init__(
        self,
        urdf: Optional[Union[str, os.PathLike]] = None,
        iterations: int = 3,
        renderer: str = "auto",
        keypoints: Optional[Union[str, os.PathLike]] = None,
        weights: Optional[Union[str, os.PathLike]] = None,
        camera_above_base: bool = True,
    ) -> None:
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)):
            raise ValueError(f"iterations must be a non-negative int, got {iterations!r}")
        if iterations < 0:
            raise ValueError(f"iterations must be a non-negative int, got {iterations}")
        self._core = _edmpose.Estimator(
            os.fspath(urdf) if urdf is not None else default_robot_urdf(),
            int(iterations),
            str(renderer),
            os.fspath(keypoints) if keypoints is not None else None,
            os.fspath(weights) if weights is not None else None,
            bool(camera_above_base),
        )
        self.iterations = int(iterations)

    @property
    def joint_names(self) -> list:
        """The chain joints, in the order of ``joints``."""
        return self._core.joint_names

    @property
    def keypoint_names(self) -> list:
        """The keypoints, in the order a ``(K, 2)`` keypoint array lists them."""
        return self._core.keypoint_names

    @property
    def held_joint_names(self) -> list:
        """The held (off-chain) joints, e.g. the Panda's finger opening."""
        return self._core.held_joint_names

    @property
    def renderer(self) -> Optional[str]:
        """The adapter the refinement renders on (None until the first refinement)."""
        return self._core.renderer

    def estimate(
        self,
        keypoints: Union[ArrayLike, Mapping[str, Sequence[float]]],
        intrinsics: ArrayLike,
        mask: Optional[ArrayLike] = None,
        camera_from_base: Optional[ArrayLike] = None,
        image_size: Optional[Tuple[int, int]] = None,
    ) -> Dict[str, Any]:
        """Estimate joints and camera pose of one image from the keypoint initializer.

        Args:
            keypoints: a ``(K, 2)`` float array of pixel ``(u, v)`` in ``keypoint_names``
                order, a NaN row for a missing keypoint; or a dict ``{name: (u, v)}`` (names
                not given are missing).
            intrinsics: the 3×3 camera matrix, or ``(fx, fy, cx, cy)``.
            mask: the robot mask, an ``(H, W)`` bool or integer array (nonzero = robot).
                Without one the refinement fits the keypoints alone.
            camera_from_base: a calibrated camera, 4×4 (held fixed); None: estimated.
            image_size: ``(width, height)``; default the mask's shape, else twice the
                principal point.

        Returns:
            A dict with the fields of ``edmpose estimate --json`` (numpy 4×4
            ``camera_from_base``).
        """
        return self._call(False, keypoints, intrinsics, mask, camera_from_base, image_size)

    def track(
        self,
        keypoints: Union[ArrayLike, Mapping[str, Sequence[float]]],
        intrinsics: ArrayLike,
        mask: Optional[ArrayLike] = None,
        camera_from_base: Optional[ArrayLike] = None,
        image_size: Optional[Tuple[int, int]] = None,
    ) -> Dict[str, Any]:
        """The next frame of a video: refined locally from the previous call's estimate.

        The first call (or the first after ``reset``) estimates from the initializer; a
        frame whose fit is lost is re-initialized (``source`` says which happened). Same
        arguments and result as ``estimate``.
        """
        return self._call(True, keypoints, intrinsics, mask, camera_from_base, image_size)

    def reset(self) -> None:
        """Forget the tracked state: the next ``track`` starts from the initializer."""
        self._core.reset()

    def _keypoint_array(self, keypoints: Any) -> np.ndarray:
        names = self._core.keypoint_names
        if isinstance(keypoints, Mapping):
            unknown = [k for k in keypoints if k not in names]
            if unknown:
                raise ValueError(
                    f"keypoint {unknown[0]!r} is not in the robot's keypoint map (it has "
                    f"{', '.join(names)})"
                )
            out = np.full((len(names), 2), np.nan)
            for i, n in enumerate(names):
                if n in keypoints and keypoints[n] is not None:
                    uv = np.asarray(keypoints[n], dtype=np.float64)
                    if uv.shape != (2,):
                        raise ValueError(f"keypoint {n!r} must be (u, v), got {keypoints[n]!r}")
                    out[i] = uv
            return out
        try:
            k = np.asarray(keypoints, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"keypoints must be a (K, 2) float array: {e}") from None
        if k.ndim != 2 or k.shape[1] != 2:
            raise ValueError(f"keypoints must have shape (K, 2), got {k.shape}")
        # The count against the keypoint map is the library's check (its message).
        return np.ascontiguousarray(k)

    def _call(self, track, keypoints, intrinsics, mask, camera_from_base, image_size):
        kp = self._keypoint_array(keypoints)
        fx, fy, cx, cy = _intrinsics(intrinsics)
        m = None
        if mask is not None:
            m = np.asarray(mask)
            if m.ndim != 2:
                raise ValueError(f"mask must be an (H, W) array, got shape {m.shape}")
            if m.dtype != np.bool_:
                if not (np.issubdtype(m.dtype, np.integer) or np.issubdtype(m.dtype, np.floating)):
                    raise ValueError(f"mask must be bool or numeric, got dtype {m.dtype}")
                m = m != 0
            m = np.ascontiguousarray(m)
        if image_size is None:
            if m is not None:
                image_size = (m.shape[1], m.shape[0])
                if not (0.0 <= cx < m.shape[1] and 0.0 <= cy < m.shape[0]):
                    raise ValueError(
                        f"mask is {m.shape[1]}×{m.shape[0]} but the principal point "
                        f"({cx}, {cy}) lies outside it: a mask of the wrong size? (pass "
                        "image_size to say the image's size)"
                    )
            else:
                image_size = (int(round(2.0 * cx)), int(round(2.0 * cy)))
        try:
            w, h = (int(v) for v in image_size)
        except (TypeError, ValueError):
            raise ValueError(f"image_size must be (width, height), got {image_size!r}") from None
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive, got {(w, h)}")
        pose = None
        if camera_from_base is not None:
            pose = np.ascontiguousarray(np.asarray(camera_from_base, dtype=np.float64))
            if pose.shape != (4, 4):
                raise ValueError(f"camera_from_base must be 4×4, got shape {pose.shape}")
        text = self._core.estimate(kp, (fx, fy, cx, cy), (w, h), m, pose, track)
        return _result(text)


def _result(text: str) -> Dict[str, Any]:
    out = json.loads(text)
    out["camera_from_base"] = np.asarray(out["camera_from_base"], dtype=np.float64)
    return out


def read_frame(
    path: Union[str, os.PathLike],
    urdf: Optional[Union[str, os.PathLike]] = None,
    keypoints: Optional[Union[str, os.PathLike]] = None,
    camera: Optional[Union[str, os.PathLike]] = None,
) -> Dict[str, Any]:
    """Read a DREAM-format frame as numpy arrays for ``Estimator.estimate``.

    Args:
        path: the frame's ``NNNNNN.json`` (``_camera_settings.json`` beside it, or
            ``camera``; the mask ``NNNNNN.mask.png`` beside it if present).
        urdf: the robot whose keypoint map orders the keypoints (default: the Panda).

    Returns:
        ``keypoints`` ``(K, 2)`` (NaN rows where missing), ``keypoint_names``,
        ``intrinsics`` 3×3, ``image_size`` ``(width, height)``, ``mask`` ``(H, W)`` bool or
        None, and the frame's ground truth for scoring: ``camera_from_base`` 4×4 and
        ``joints`` by name (None where the frame has none), and ``name``.
    """
    return _edmpose.read_frame(
        os.fspath(path),
        os.fspath(urdf) if urdf is not None else default_robot_urdf(),
        os.fspath(keypoints) if keypoints is not None else None,
        os.fspath(camera) if camera is not None else None,
    )
