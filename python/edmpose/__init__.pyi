"""Type stubs of the ``edmpose`` package (the docstrings are in ``__init__.py``)."""

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

__version__: str

ArrayLike = Union[np.ndarray, Sequence[Any]]
PathLike = Union[str, os.PathLike]

def assets_dir() -> str: ...
def default_robot_urdf() -> str: ...
def example_frame() -> str: ...
def read_frame(
    path: PathLike,
    urdf: Optional[PathLike] = None,
    keypoints: Optional[PathLike] = None,
    camera: Optional[PathLike] = None,
) -> Dict[str, Any]: ...

class Estimator:
    iterations: int
    def __init__(
        self,
        urdf: Optional[PathLike] = None,
        iterations: int = 3,
        renderer: str = "auto",
        keypoints: Optional[PathLike] = None,
        weights: Optional[PathLike] = None,
        camera_above_base: bool = True,
    ) -> None: ...
    @property
    def joint_names(self) -> List[str]: ...
    @property
    def keypoint_names(self) -> List[str]: ...
    @property
    def held_joint_names(self) -> List[str]: ...
    @property
    def renderer(self) -> Optional[str]: ...
    def estimate(
        self,
        keypoints: Union[ArrayLike, Mapping[str, Sequence[float]]],
        intrinsics: ArrayLike,
        mask: Optional[ArrayLike] = None,
        camera_from_base: Optional[ArrayLike] = None,
        image_size: Optional[Tuple[int, int]] = None,
    ) -> Dict[str, Any]: ...
    def track(
        self,
        keypoints: Union[ArrayLike, Mapping[str, Sequence[float]]],
        intrinsics: ArrayLike,
        mask: Optional[ArrayLike] = None,
        camera_from_base: Optional[ArrayLike] = None,
        image_size: Optional[Tuple[int, int]] = None,
    ) -> Dict[str, Any]: ...
    def reset(self) -> None: ...
