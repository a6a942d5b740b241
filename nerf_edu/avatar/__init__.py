"""Head avatars (Chapter 7): a procedural parametric head, INSTA's data layout, nearest-triangle
queries (the kd-tree reference and the BVH the trainer uses), the skip of samples far from the
mesh, the tracked-mesh deformation into canonical space, the avatar field and its trainer.

>>> from nerf_edu.avatar import make_head, NearestTriangle, MeshBVH, triangle_frames, open_insta
>>> from nerf_edu.avatar import AvatarConfig, AvatarField, train_avatar
"""

from nerf_edu.avatar.band import BandGrid, RaySamples, march_rays
from nerf_edu.avatar.bvh import MeshBVH, WarpMeshBVH, make_bvh
from nerf_edu.avatar.config import AVATAR_MODELS, AvatarConfig, AvatarError
from nerf_edu.avatar.deform import (
    INSTA_DISTANCE_THRESHOLD_M,
    CanonicalSamples,
    TriangleFrames,
    drop_far_samples,
    map_directions,
    map_points,
    to_canonical,
    triangle_frames,
)
from nerf_edu.avatar.field import AvatarField, mouth_region, render_samples
from nerf_edu.avatar.frames import FrameGeometry, FrameStore, RayBatch
from nerf_edu.avatar.groundtruth import Frame, camera_rays, render_mesh, vertex_normals
from nerf_edu.avatar.head import EXPRESSION_NAMES, HeadModel, euler_rotation, make_head
from nerf_edu.avatar.ict import load_ict_model, make_ict_scene
from nerf_edu.avatar.insta import (
    InstaFrame,
    InstaFrames,
    InstaSplit,
    load_insta,
    open_insta,
    read_obj,
    write_obj,
)
from nerf_edu.avatar.nearest import (
    MeshSequenceIndex,
    NearestResult,
    NearestTriangle,
    closest_point_on_triangle,
    nearest_triangle_brute,
)
from nerf_edu.avatar.runs import evaluate_avatar_run, main_job, render_avatar_run
from nerf_edu.avatar.scene import ensure_head_scene, frame_camera, make_head_scene, write_sequence
from nerf_edu.avatar.sequence import MotionSequence, random_sequence, smooth_signal
from nerf_edu.avatar.train import (
    AvatarData,
    AvatarResult,
    AvatarTraining,
    evaluate_avatar,
    train_avatar,
)

__all__ = [
    "AVATAR_MODELS",
    "AvatarConfig",
    "AvatarData",
    "AvatarError",
    "AvatarField",
    "AvatarResult",
    "AvatarTraining",
    "BandGrid",
    "CanonicalSamples",
    "EXPRESSION_NAMES",
    "Frame",
    "FrameGeometry",
    "FrameStore",
    "HeadModel",
    "INSTA_DISTANCE_THRESHOLD_M",
    "InstaFrame",
    "InstaFrames",
    "InstaSplit",
    "MeshBVH",
    "MeshSequenceIndex",
    "MotionSequence",
    "NearestResult",
    "NearestTriangle",
    "RayBatch",
    "RaySamples",
    "TriangleFrames",
    "WarpMeshBVH",
    "camera_rays",
    "closest_point_on_triangle",
    "drop_far_samples",
    "ensure_head_scene",
    "euler_rotation",
    "evaluate_avatar",
    "evaluate_avatar_run",
    "frame_camera",
    "load_ict_model",
    "load_insta",
    "main_job",
    "make_bvh",
    "make_head",
    "make_head_scene",
    "make_ict_scene",
    "map_directions",
    "map_points",
    "march_rays",
    "mouth_region",
    "nearest_triangle_brute",
    "open_insta",
    "random_sequence",
    "read_obj",
    "render_avatar_run",
    "render_mesh",
    "render_samples",
    "smooth_signal",
    "to_canonical",
    "train_avatar",
    "triangle_frames",
    "vertex_normals",
    "write_obj",
    "write_sequence",
]
