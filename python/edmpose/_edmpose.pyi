"""Type stubs of the compiled core (use the ``edmpose`` package's wrappers)."""

from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import numpy.typing as npt

__version__: str

class Estimator:
    def __init__(
        self,
        urdf: str,
        iterations: int,
        renderer: str,
        keypoints: Optional[str] = None,
        weights: Optional[str] = None,
        camera_above_base: bool = True,
    ) -> None: ...
    def estimate(
        self,
        keypoints: npt.NDArray[np.float64],
        intrinsics: Tuple[float, float, float, float],
        image_size: Tuple[int, int],
        mask: Optional[npt.NDArray[np.bool_]] = None,
        camera_from_base: Optional[npt.NDArray[np.float64]] = None,
        track: bool = False,
    ) -> str: ...
    def reset(self) -> None: ...
    @property
    def joint_names(self) -> List[str]: ...
    @property
    def keypoint_names(self) -> List[str]: ...
    @property
    def held_joint_names(self) -> List[str]: ...
    @property
    def urdf(self) -> str: ...
    @property
    def renderer(self) -> Optional[str]: ...

def read_frame(
    path: str, urdf: str, keypoints: Optional[str] = None, camera: Optional[str] = None
) -> Dict[str, Any]: ...
def default_robot_urdf() -> str: ...
def assets_dir() -> str: ...
