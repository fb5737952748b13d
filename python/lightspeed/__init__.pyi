from os import PathLike
from typing import Dict, List, Optional, Union

import numpy as np
import numpy.typing as npt

DEFAULT_MODEL: str

class Denoiser:
    """A denoising model opened on one runtime (see help(lightspeed.Denoiser.__init__))."""

    def __init__(
        self,
        model: Optional[Union[str, PathLike]] = None,
        runtime: str = "tract",
        precision: Optional[str] = None,
        threads: int = 0,
        quality: Optional[str] = None,
        aux: Optional[str] = None,
    ) -> None: ...
    @property
    def features(self) -> List[str]: ...
    @property
    def aux(self) -> str: ...
    @property
    def recurrent(self) -> bool: ...
    def denoise(
        self,
        color: npt.NDArray[np.float32],
        albedo: Optional[npt.NDArray[np.float32]] = None,
        normal: Optional[npt.NDArray[np.float32]] = None,
        roughness: Optional[npt.NDArray[np.float32]] = None,
        depth: Optional[npt.NDArray[np.float32]] = None,
        out: Optional[npt.NDArray[np.float32]] = None,
    ) -> npt.NDArray[np.float32]: ...

class Sequence:
    """The state of one camera path: denoise() runs a frame and carries the state (a recurrent
    model gets the previous output warped into the frame; a per-frame model's output is
    filtered); filter() blends a denoised frame with the previous filtered one, reprojected
    from depth and the two cameras (temporal accumulation)."""

    def __init__(self, alpha: float = 0.2) -> None: ...
    def denoise(
        self,
        denoiser: Denoiser,
        color: npt.NDArray[np.float32],
        depth: npt.NDArray[np.float32],
        camera: npt.NDArray[np.float32],
        fov_deg: float = 70.0,
        albedo: Optional[npt.NDArray[np.float32]] = None,
        normal: Optional[npt.NDArray[np.float32]] = None,
        roughness: Optional[npt.NDArray[np.float32]] = None,
    ) -> npt.NDArray[np.float32]: ...
    def filter(
        self,
        output: npt.NDArray[np.float32],
        depth: npt.NDArray[np.float32],
        camera: npt.NDArray[np.float32],
        fov_deg: float = 70.0,
        normal: Optional[npt.NDArray[np.float32]] = None,
    ) -> npt.NDArray[np.float32]: ...
    def reset(self) -> None: ...

def read_exr(path: Union[str, PathLike]) -> Dict[str, npt.NDArray[np.float32]]: ...
