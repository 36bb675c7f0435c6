"""D³Fields engine: fuse multi-view RGB-D, descriptors and masks into a 3D field (numpy in, numpy out)."""

from typing import Any, Dict, List, Optional, Sequence, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

from .errors import DeviceError as DeviceError
from .errors import DeviceLostError as DeviceLostError
from .errors import Error as Error
from .errors import InputError as InputError
from .errors import MemoryBudgetError as MemoryBudgetError
from .errors import StaleFieldError as StaleFieldError
from .errors import UnsupportedError as UnsupportedError

FAR: float
__version__: str
DEFAULT_SEMANTIC_COUNT: int
DEFAULT_SEMANTIC_VOXEL: float
"""Distance reported for points no view sees."""

Vec3 = Union[Tuple[float, float, float], Sequence[float]]

class Adapter(TypedDict):
    name: str
    kind: str
    software: bool
    note: Optional[str]

class Instance(TypedDict):
    id: int
    label: str
    views: Dict[int, int]
    voxels: int
    confidence: float

class Engine:
    """A backend: "auto" (hardware GPU, else CPU), "gpu" (hardware, else the software adapter) or "cpu"."""

    def __init__(self, backend: str = "auto") -> None: ...
    @property
    def adapter(self) -> Adapter: ...
    def destroy_device(self) -> None:
        """Loses the GPU device on purpose (fault injection): later calls raise DeviceLostError."""
    @property
    def device_objects(self) -> Optional[Dict[str, int]]:
        """Live GPU buffers, their bytes, bind groups and pipelines; None on the CPU backend."""
    def fuse(
        self,
        frame: Frame,
        mu: float = 0.02,
        projection: Optional[npt.NDArray[np.float32]] = None,
        weighted: bool = False,
        f16: bool = False,
        features: Optional[Dinov2] = None,
        bgr: bool = False,
    ) -> Field:
        """Uploads a frame; a later fuse on the same engine replaces the returned field. With
        `features`, the descriptor maps are computed from the colour images by that model on this
        engine (on a GPU they never leave the device); the frame's own maps are not used."""
    def features(self, images: List[npt.NDArray[np.uint8]], model: Dinov2, bgr: bool = False) -> List[Any]:
        """The (H/10, W/10, C) float32 maps of (H, W, 3) uint8 images of one size, computed by
        `model` on this engine (its weights uploaded once per engine) and read back."""

class Field:
    """A frame uploaded to an engine."""

    def query(
        self,
        points: npt.NDArray[np.float32],
        outputs: Optional[List[str]] = None,
        out: Optional[Dict[str, np.ndarray]] = None,
    ) -> Dict[str, np.ndarray]:
        """(N, 3) float32 points -> {"dist" (N,), "valid" (N,), "features" (N, C), "instance" (N, M), "color" (N, 3)}."""
    @property
    def last_timings(self) -> Dict[str, float]:
        """The engine's time for the last query: {"fuse_ms", "readback_ms", "kernel_ms" (GPU
        timestamps, or None), "rust_ms"}."""
    def grid(
        self, lower: Vec3, upper: Vec3, step: float, outputs: Optional[List[str]] = None
    ) -> Dict[str, np.ndarray]:
        """The outputs on the cell centres of a grid, shaped (nx, ny, nz[, C])."""
    def mesh(
        self,
        lower: Vec3,
        upper: Vec3,
        step: float = 0.004,
        color: str = "rgb",
        closed: bool = False,
        instances: bool = False,
    ) -> Dict[str, Any]:
        """Marching cubes at level 0 over observed surfaces (watertight when `closed`):
        {"positions", "normals", "triangles" (uint32), "colors" (uint8)}; with `instances`, also
        "parts": one such dict per consistent instance and the background, each with its "id"."""
    def pixel_descriptor(self, view: int, u: float, v: float) -> npt.NDArray[np.float32]:
        """The descriptor (C,) at pixel (u, v) of a view's map as the field holds it (for maps a
        model computed on a GPU, only the four cells read come back)."""
    def query_features_f16(self, points: npt.NDArray[np.float32]) -> npt.NDArray[np.float16]:
        """(N, 3) float32 points -> the fused descriptors (N, C) as float16 (half the memory and,
        on a GPU, half the readback of query(...)["features"])."""
    def similarity(self, descriptor: npt.NDArray[np.float32], points: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """Cosine similarity of the fused descriptors at (N, 3) points to a (C,) descriptor -> (N,),
        or to (K, C) references -> (N, K), without materialising the descriptors."""
    def semantic_points(
        self,
        count: int = ...,
        workspace: Optional[Tuple[Vec3, Vec3]] = None,
        voxel: float = ...,
        references: Optional[npt.NDArray[np.float32]] = None,
        outputs: Optional[List[str]] = None,
    ) -> Dict[str, Any]:
        """GenDP's semantic points of this field's frame: observed points inside the workspace,
        averaged per voxel, `count` of them by farthest point sampling, and the field there:
        {"positions" (N, 3), "dist" (N,), "similarity" (N, K), "instance" (N, I), "color" (N, 3),
        "candidates", "timings"}; outputs among dist, similarity, instance, color (default all
        the frame offers, similarity with references)."""

class Frame:
    """All views of one time step."""

    @staticmethod
    def from_arrays(views: List[Dict[str, object]]) -> Frame:
        """Per view: depth (H, W) float32 m, K (3, 3) or [fx, fy, cx, cy], world_to_camera (4, 4),
        optional color (H, W, 3) uint8, features (h, w, C) float16/32, masks (H, W) uint8 with
        instances [{"id", "label", "confidence"}]."""
    @property
    def views(self) -> int: ...
    @property
    def feature_channels(self) -> Optional[int]: ...
    def pixel_descriptor(self, view: int, u: float, v: float) -> npt.NDArray[np.float32]: ...

def dinov2_spec(spec: str) -> Optional[Tuple[str, str]]:
    """(weights path, precision name) of a ``dinov2:PATH`` or ``dinov2-f16:PATH`` descriptor
    source, None for any other value."""

class Dinov2:
    """A DINOv2 ViT/14 (the authors' or Hugging Face's safetensors layout; convert the authors'
    .pth with `python -m d3fields.tools convert-dinov2 IN.pth OUT.safetensors`), run on the host."""

    def __init__(self, path: str, precision: str = "f32") -> None:
        """`precision`: how engines hold the model ("f32"; "f16_weights": float16 matrices;
        "f16": float16 weights and activations); the model's own host calls stay float32."""
    @staticmethod
    def random(name: str, seed: int = 0, precision: str = "f32") -> Dinov2:
        """A released configuration ("vits14", "vitb14", "vitl14", each with "_reg") with random weights."""
    def with_precision(self, precision: str) -> Dinov2:
        """The same model (its weights shared) held by engines at another precision."""
    @property
    def precision(self) -> str: ...
    @property
    def config(self) -> Dict[str, int]: ...
    def features(self, image: npt.NDArray[np.uint8], bgr: bool = False, timings: bool = False) -> Any:
        """The (H/10, W/10, C) float32 map of an (H, W, 3) uint8 RGB image, as the public
        implementation computes it; with `timings`, (map, {"embed", "attention", "mlp", "norm"})."""
    def features_batch(self, images: List[npt.NDArray[np.uint8]], bgr: bool = False, timings: bool = False) -> Any:
        """The maps of several images of one size, run as one batch."""
    def frame(self, frame: Frame, bgr: bool = False) -> Frame:
        """`frame` with every view's descriptor map computed from its colour image."""

class Scene:
    """A scene folder in the on-disk layout."""

    @staticmethod
    def load(path: str) -> Scene: ...
    @property
    def frames(self) -> List[int]: ...
    @property
    def workspace(self) -> Optional[Tuple[Tuple[float, float, float], Tuple[float, float, float]]]: ...
    @property
    def queries(self) -> List[str]: ...
    @property
    def mu(self) -> float:
        """The truncation distance of scene.json (the engine's default when it gives none)."""
    @property
    def missing_views(self) -> List[Tuple[int, int]]:
        """(camera, frame) depth images missing where another camera has the frame."""
    def require_complete(self) -> None:
        """Raises InputError naming the missing views when a camera lacks a frame another has."""
    def frame(self, t: int) -> Frame: ...

def associate(
    frame: Frame,
    labels: List[str],
    workspace: Optional[Tuple[Vec3, Vec3]] = None,
    voxel: float = 0.03,
) -> Tuple[List[Instance], Frame]:
    """Consistent instance ids across views: the instances and the relabelled frame."""

class TrackedInstance(TypedDict):
    id: int
    label: str
    points: npt.NDArray[np.float32]
    confidence: npt.NDArray[np.float32]
    held: float
    lost: bool

class GoalInstance(TypedDict):
    id: int
    label: str
    goal_mask_id: Optional[int]
    already_there: bool
    cost: float
    confidence: float

class Goal:
    """A goal image as a reference camera sees it, with its descriptor map and optional masks."""

    @staticmethod
    def from_arrays(
        color: npt.NDArray[np.uint8],
        features: np.ndarray,
        K: Union[np.ndarray, Sequence[float]],
        world_to_camera: np.ndarray,
        masks: Optional[npt.NDArray[np.uint8]] = None,
        instances: Optional[List[Dict[str, object]]] = None,
    ) -> Goal: ...
    @staticmethod
    def load(path: str) -> Goal: ...
    @property
    def size(self) -> Tuple[int, int]: ...

class Tracker:
    """Keypoints of a frame's instances followed online (initialised on the consistent frame)."""

    def __init__(
        self,
        engine: Engine,
        frame: Frame,
        instances: List[Instance],
        keypoints: int = 100,
        mu: float = 0.02,
        iterations: int = 100,
        pivot: str = "centroid",
        warm_start: bool = False,
    ) -> None: ...
    def step(self, frame: Frame) -> List[TrackedInstance]: ...
    @property
    def keypoints(self) -> List[TrackedInstance]: ...
    def apply_motion(self, id: int, transform: np.ndarray) -> None:
        """Moves an instance's keypoints by a known rigid (4, 4) world motion."""
    @property
    def instances(self) -> List[Dict[str, Any]]: ...

class Rearranger:
    """A rearrangement session: observe, next_action, execute it, report, observe again."""

    def __init__(
        self,
        engine: Engine,
        goal: Goal,
        labels: Optional[List[str]] = None,
        task: str = "pick-place",
        dynamics: str = "analytic",
        keypoints: int = 40,
        samples: int = 1024,
        iterations: int = 20,
        seed: int = 0,
        workspace: Optional[Tuple[Vec3, Vec3]] = None,
        mu: float = 0.02,
        placed_m: Optional[float] = None,
        placed_deg: Optional[float] = None,
        grasps: bool = True,
        reach: Optional[Tuple[Vec3, float, float]] = None,
        reacquire: bool = True,
        association_voxel: Optional[float] = None,
        descriptors: str = "fused",
        features: Optional["Dinov2"] = None,
        bgr: bool = False,
        confirm_placed: Optional[bool] = None,
        reacquire_pushed: Optional[bool] = None,
    ) -> None:
        """`association_voxel`: the association's voxel (metres, default 0.03); an instance needs
        10 voxels of observed surface, so objects of about 5 cm want 0.015. `descriptors`: the
        goal match's keypoint descriptors, "fused" (the field's) or "raw" (the RGBD+DINOv2
        ablation: each keypoint's nearest view pixel's own descriptor). `features`: every
        observed frame's descriptor maps computed from its colour images by this model on the
        session's engine (on a GPU they never leave the device; `bgr`: BGR images); refused
        with "raw", whose descriptors are read from the frames' maps on the host.
        `confirm_placed` (default: the library's): with a learned push model that corrects the
        rule, an object counts as placed only when the rule's plan would leave it too, and is
        otherwise pushed as the rule plans. `reacquire_pushed` (default: the library's): every
        pushed object is looked for again in the next frame's masks."""
    def observe(self, frame: Frame) -> Dict[str, Any]:
        """{"objects": [{"id", "label", "points", "confidence", "held", "lost", "goal_mask_id",
        "already_there", "cost"}], "time_ms"}; association on the first frame, tracking after."""
    def next_action(self) -> Dict[str, Any]:
        """{"id", "kind" ("pick-place" | "push" | "set-aside" | "done"), "object",
        "object_transform", "start", "end", "making_room_for", "reason", "candidates", "decision_ms"}."""
    def report(self, id: int, outcome: str) -> None:
        """Outcome "executed" or "failed" of the latest action issued."""
    @property
    def attempts(self) -> List[Dict[str, Any]]:
        """[{"id", "kind", "object", ..., "outcome", "observed_error_m", "observed_error_deg",
        "observed_move_m", "observed_turn_deg"}]: where the next observation found the object
        against where the outcome should have left it, and against where it was."""

def precision_recall(
    similarity: npt.NDArray[np.float32],
    positive: npt.NDArray[np.bool_],
    thresholds: Optional[List[float]] = None,
) -> Dict[str, Any]:
    """Precision and recall at similarity thresholds (supplement Eq. 3, `d3fields pr`'s curve):
    {"thresholds", "precision", "recall" (T,), "auc"}; thresholds default to -1..1 by 0.01."""

def match_goal(engine: Engine, tracker: Tracker, goal: Goal) -> List[GoalInstance]:
    """Goal correspondences and assignment of every tracked instance, with its current task loss."""

def plan(
    engine: Engine,
    tracker: Tracker,
    goal: Goal,
    object: int,
    task: str = "pick-place",
    samples: int = 1024,
    horizon: Optional[int] = None,
    iterations: int = 20,
    seed: int = 0,
    workspace: Optional[Tuple[Vec3, Vec3]] = None,
    dynamics: str = "analytic",
) -> Dict[str, Any]:
    """Sampling-MPC plan for tracked instance `object` ("pick-place" or "push"), as plan.json;
    `dynamics` "analytic", "learned" or "learned:PATH" (push only)."""

def plan_pile(
    engine: Engine,
    particles: npt.NDArray[np.float32],
    goal: npt.NDArray[np.float32],
    samples: int = 1024,
    horizon: int = 3,
    iterations: int = 20,
    seed: int = 0,
    workspace: Optional[Tuple[Vec3, Vec3]] = None,
    max_length: float = 0.2,
    half_width: float = 0.03,
    model: str = "sweep",
) -> Dict[str, Any]:
    """Pushes gathering a pile ((N, 2) table-plane particles) into the goal pile ((G, 2)) with
    the Chamfer cost; `model` "sweep", "learned" (the shipped pile model) or "learned:PATH":
    {"actions" (horizon, 4), "cost", "start_cost", "history", "predicted" (N, 2)}."""
