# Hand-written stub of the Rust extension module (checked by `mypy.stubtest ggsd._geom`).
# Private: users call the validated wrappers in `ggsd.geom`. Native signatures are strict:
# C-contiguous arrays of exactly the dtypes below.

import typing
from typing import Optional

import numpy as np
import numpy.typing as npt

COORD_MIN: int
COORD_MAX: int
BATCH_MAX: int

class GeomError(ValueError): ...
class ShapeError(GeomError): ...

def num_threads() -> int: ...

# --- cameras: projection, fusion, mesh depth rendering --------------------------------------
def project_points(
    points: npt.NDArray[np.float64],
    intrinsics: npt.NDArray[np.float64],
    world_to_camera: npt.NDArray[np.float64],
    image_size: tuple[int, int],
    *,
    depth: Optional[typing.Union[npt.NDArray[np.uint16], npt.NDArray[np.float32]]] = None,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = 0,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_], npt.NDArray[np.float32]]: ...
def project_visible_points(
    points: npt.NDArray[np.float64],
    intrinsics: npt.NDArray[np.float64],
    world_to_camera: npt.NDArray[np.float64],
    image_size: tuple[int, int],
    *,
    depth: Optional[typing.Union[npt.NDArray[np.uint16], npt.NDArray[np.float32]]] = None,
    depth_scale: float = 1000.0,
    relative_depth_tolerance: float = 0.25,
    absolute_depth_tolerance: float = 0.0,
    border: int = 0,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int32]]: ...
def view_weights(
    points: npt.NDArray[np.float64],
    intrinsics: npt.NDArray[np.float64],
    world_to_camera: npt.NDArray[np.float64],
    image_size: tuple[int, int],
    visible: npt.NDArray[np.bool_],
    *,
    weighting: str,
    normals: Optional[npt.NDArray[np.float32]] = None,
) -> npt.NDArray[np.float32]: ...

@typing.final
class FusionAccumulator:
    def __new__(cls, num_points: int, channels: int) -> FusionAccumulator: ...
    @property
    def num_points(self) -> int: ...
    @property
    def channels(self) -> int: ...
    @property
    def num_views(self) -> int: ...
    def add_view(
        self,
        pixels: npt.NDArray[np.int64],
        image_size: tuple[int, int],
        features: npt.NDArray[np.float32],
        *,
        bilinear: bool = False,
        weights: Optional[npt.NDArray[np.float32]] = None,
        channels_last: bool = False,
    ) -> None: ...
    def add_view_from_camera(
        self,
        points: typing.Union[npt.NDArray[np.float64], PointBlocks],
        intrinsics: npt.NDArray[np.float64],
        world_to_camera: npt.NDArray[np.float64],
        image_size: tuple[int, int],
        features: npt.NDArray[np.float32],
        *,
        depth: Optional[typing.Union[npt.NDArray[np.uint16], npt.NDArray[np.float32]]] = None,
        depth_scale: float = 1000.0,
        relative_depth_tolerance: float = 0.25,
        absolute_depth_tolerance: float = 0.0,
        border: int = 0,
        bilinear: bool = False,
        channels_last: bool = False,
    ) -> None: ...
    def means(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
    def means_f16(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
    def take_means(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
    def take_means_f16(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
    def counts(self) -> npt.NDArray[np.int64]: ...

@typing.final
class PointBlocks:
    def __new__(cls, points: npt.NDArray[np.float64]) -> PointBlocks: ...
    @property
    def num_points(self) -> int: ...
    @property
    def num_blocks(self) -> int: ...

@typing.final
class MeshRaycaster:
    def __new__(
        cls, vertices: npt.NDArray[np.float32], faces: npt.NDArray[np.int64]
    ) -> MeshRaycaster: ...
    @property
    def num_triangles(self) -> int: ...
    def render_depth(
        self,
        intrinsics: npt.NDArray[np.float64],
        world_to_camera: npt.NDArray[np.float64],
        image_size: tuple[int, int],
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]: ...
    def cast_rays(
        self,
        origins: npt.NDArray[np.float32],
        directions: npt.NDArray[np.float32],
        *,
        max_distance: float = ...,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]: ...

# --- voxel hashing and kernel maps ---------------------------------------------------------
def voxelize(
    points: typing.Union[npt.NDArray[np.float32], npt.NDArray[np.float64]],
    voxel_size: float,
    *,
    batch: Optional[npt.NDArray[np.int64]] = None,
) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.int64], npt.NDArray[np.int64]]: ...
def downsample(
    coords: npt.NDArray[np.int32], *, tensor_stride: int, stride: int
) -> npt.NDArray[np.int32]: ...
def kernel_map(
    in_coords: npt.NDArray[np.int32],
    out_coords: npt.NDArray[np.int32],
    *,
    kernel_size: int,
    tensor_stride: int,
    dilation: int,
    transposed: bool,
) -> tuple[
    npt.NDArray[np.int32], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]
]: ...

# --- superpoints ---------------------------------------------------------------------------
def estimate_normals(
    points: npt.NDArray[np.float32], *, radius: float, max_neighbors: int
) -> npt.NDArray[np.float32]: ...
def supervoxels(
    points: npt.NDArray[np.float32],
    colors: npt.NDArray[np.float32],
    normals: Optional[npt.NDArray[np.float32]] = None,
    *,
    voxel_size: float,
    seed_spacing: float,
    search_radius: float,
    w_color: float,
    w_spatial: float,
    w_normal: float,
    normal_radius: Optional[float] = None,
    adjacency_radius: Optional[float] = None,
) -> tuple[npt.NDArray[np.int64], int, int, int, int]: ...
def ransac_plane(
    points: npt.NDArray[np.float32],
    *,
    threshold: float,
    iterations: int,
    probability: float,
    seed: int,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
def euclidean_clusters(
    points: npt.NDArray[np.float32], *, radius: float, min_size: int
) -> npt.NDArray[np.int64]: ...
def outdoor_superpoints(
    points: npt.NDArray[np.float32],
    *,
    plane_threshold: float,
    cluster_radius: float,
    iterations: int,
    probability: float,
    seed: int,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.bool_]]: ...
