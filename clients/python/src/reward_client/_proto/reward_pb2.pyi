from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TemplateSet(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TEMPLATE_SET_NONE: _ClassVar[TemplateSet]
    TEMPLATE_SET_PHOTO: _ClassVar[TemplateSet]
    TEMPLATE_SET_IMAGENET80: _ClassVar[TemplateSet]
    TEMPLATE_SET_CUSTOM: _ClassVar[TemplateSet]
TEMPLATE_SET_NONE: TemplateSet
TEMPLATE_SET_PHOTO: TemplateSet
TEMPLATE_SET_IMAGENET80: TemplateSet
TEMPLATE_SET_CUSTOM: TemplateSet

class Image(_message.Message):
    __slots__ = ("encoded", "raw")
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    encoded: bytes
    raw: RawImage
    def __init__(self, encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("width", "height", "rgb")
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    RGB_FIELD_NUMBER: _ClassVar[int]
    width: int
    height: int
    rgb: bytes
    def __init__(self, width: _Optional[int] = ..., height: _Optional[int] = ..., rgb: _Optional[bytes] = ...) -> None: ...

class Embedding(_message.Message):
    __slots__ = ("values",)
    VALUES_FIELD_NUMBER: _ClassVar[int]
    values: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, values: _Optional[_Iterable[float]] = ...) -> None: ...

class EmbedRequest(_message.Message):
    __slots__ = ("images", "texts")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    TEXTS_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedCompositeFieldContainer[Image]
    texts: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, images: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., texts: _Optional[_Iterable[str]] = ...) -> None: ...

class EmbedResponse(_message.Message):
    __slots__ = ("images", "texts")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    TEXTS_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedCompositeFieldContainer[Embedding]
    texts: _containers.RepeatedCompositeFieldContainer[Embedding]
    def __init__(self, images: _Optional[_Iterable[_Union[Embedding, _Mapping]]] = ..., texts: _Optional[_Iterable[_Union[Embedding, _Mapping]]] = ...) -> None: ...

class SimilarityRequest(_message.Message):
    __slots__ = ("images", "text", "templates", "custom_templates", "low", "high", "baseline", "alpha", "texts", "prompt", "goal_embedding")
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    TEMPLATES_FIELD_NUMBER: _ClassVar[int]
    CUSTOM_TEMPLATES_FIELD_NUMBER: _ClassVar[int]
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    BASELINE_FIELD_NUMBER: _ClassVar[int]
    ALPHA_FIELD_NUMBER: _ClassVar[int]
    TEXTS_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    GOAL_EMBEDDING_FIELD_NUMBER: _ClassVar[int]
    images: _containers.RepeatedCompositeFieldContainer[Image]
    text: str
    templates: TemplateSet
    custom_templates: _containers.RepeatedScalarFieldContainer[str]
    low: float
    high: float
    baseline: str
    alpha: float
    texts: _containers.RepeatedScalarFieldContainer[str]
    prompt: str
    goal_embedding: Embedding
    def __init__(self, images: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., text: _Optional[str] = ..., templates: _Optional[_Union[TemplateSet, str]] = ..., custom_templates: _Optional[_Iterable[str]] = ..., low: _Optional[float] = ..., high: _Optional[float] = ..., baseline: _Optional[str] = ..., alpha: _Optional[float] = ..., texts: _Optional[_Iterable[str]] = ..., prompt: _Optional[str] = ..., goal_embedding: _Optional[_Union[Embedding, _Mapping]] = ...) -> None: ...

class SimilarityResponse(_message.Message):
    __slots__ = ("similarities", "rewards")
    SIMILARITIES_FIELD_NUMBER: _ClassVar[int]
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    similarities: _containers.RepeatedScalarFieldContainer[float]
    rewards: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, similarities: _Optional[_Iterable[float]] = ..., rewards: _Optional[_Iterable[float]] = ...) -> None: ...

class InfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class TowerInfo(_message.Message):
    __slots__ = ("max_batch", "max_delay_us", "queue_size", "onnx_file")
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_DELAY_US_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    ONNX_FILE_FIELD_NUMBER: _ClassVar[int]
    max_batch: int
    max_delay_us: int
    queue_size: int
    onnx_file: str
    def __init__(self, max_batch: _Optional[int] = ..., max_delay_us: _Optional[int] = ..., queue_size: _Optional[int] = ..., onnx_file: _Optional[str] = ...) -> None: ...

class InfoResponse(_message.Message):
    __slots__ = ("model_path", "embedding_dim", "image_size", "context_length", "vision", "text", "server_version", "quantized", "max_images_per_request", "max_pixels_per_image", "model_fingerprint", "heads", "prompts", "device", "random_weights", "precision", "device_reason", "fidelity")
    MODEL_PATH_FIELD_NUMBER: _ClassVar[int]
    EMBEDDING_DIM_FIELD_NUMBER: _ClassVar[int]
    IMAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_LENGTH_FIELD_NUMBER: _ClassVar[int]
    VISION_FIELD_NUMBER: _ClassVar[int]
    TEXT_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    QUANTIZED_FIELD_NUMBER: _ClassVar[int]
    MAX_IMAGES_PER_REQUEST_FIELD_NUMBER: _ClassVar[int]
    MAX_PIXELS_PER_IMAGE_FIELD_NUMBER: _ClassVar[int]
    MODEL_FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    HEADS_FIELD_NUMBER: _ClassVar[int]
    PROMPTS_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    RANDOM_WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    PRECISION_FIELD_NUMBER: _ClassVar[int]
    DEVICE_REASON_FIELD_NUMBER: _ClassVar[int]
    FIDELITY_FIELD_NUMBER: _ClassVar[int]
    model_path: str
    embedding_dim: int
    image_size: int
    context_length: int
    vision: TowerInfo
    text: TowerInfo
    server_version: str
    quantized: bool
    max_images_per_request: int
    max_pixels_per_image: int
    model_fingerprint: str
    heads: _containers.RepeatedCompositeFieldContainer[HeadInfo]
    prompts: _containers.RepeatedCompositeFieldContainer[PromptInfo]
    device: str
    random_weights: bool
    precision: str
    device_reason: str
    fidelity: float
    def __init__(self, model_path: _Optional[str] = ..., embedding_dim: _Optional[int] = ..., image_size: _Optional[int] = ..., context_length: _Optional[int] = ..., vision: _Optional[_Union[TowerInfo, _Mapping]] = ..., text: _Optional[_Union[TowerInfo, _Mapping]] = ..., server_version: _Optional[str] = ..., quantized: _Optional[bool] = ..., max_images_per_request: _Optional[int] = ..., max_pixels_per_image: _Optional[int] = ..., model_fingerprint: _Optional[str] = ..., heads: _Optional[_Iterable[_Union[HeadInfo, _Mapping]]] = ..., prompts: _Optional[_Iterable[_Union[PromptInfo, _Mapping]]] = ..., device: _Optional[str] = ..., random_weights: _Optional[bool] = ..., precision: _Optional[str] = ..., device_reason: _Optional[str] = ..., fidelity: _Optional[float] = ...) -> None: ...

class PromptInfo(_message.Message):
    __slots__ = ("name", "path", "goal", "context_vectors", "references", "sha256")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    GOAL_FIELD_NUMBER: _ClassVar[int]
    CONTEXT_VECTORS_FIELD_NUMBER: _ClassVar[int]
    REFERENCES_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    name: str
    path: str
    goal: str
    context_vectors: int
    references: int
    sha256: str
    def __init__(self, name: _Optional[str] = ..., path: _Optional[str] = ..., goal: _Optional[str] = ..., context_vectors: _Optional[int] = ..., references: _Optional[int] = ..., sha256: _Optional[str] = ...) -> None: ...

class HeadInfo(_message.Message):
    __slots__ = ("name", "path", "num_frames", "pooling", "reward_mean", "reward_std", "hidden", "sha256", "clip_fingerprint")
    NAME_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    NUM_FRAMES_FIELD_NUMBER: _ClassVar[int]
    POOLING_FIELD_NUMBER: _ClassVar[int]
    REWARD_MEAN_FIELD_NUMBER: _ClassVar[int]
    REWARD_STD_FIELD_NUMBER: _ClassVar[int]
    HIDDEN_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    CLIP_FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    name: str
    path: str
    num_frames: int
    pooling: str
    reward_mean: float
    reward_std: float
    hidden: int
    sha256: str
    clip_fingerprint: str
    def __init__(self, name: _Optional[str] = ..., path: _Optional[str] = ..., num_frames: _Optional[int] = ..., pooling: _Optional[str] = ..., reward_mean: _Optional[float] = ..., reward_std: _Optional[float] = ..., hidden: _Optional[int] = ..., sha256: _Optional[str] = ..., clip_fingerprint: _Optional[str] = ...) -> None: ...

class Trajectory(_message.Message):
    __slots__ = ("frames", "instruction")
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    frames: _containers.RepeatedCompositeFieldContainer[Image]
    instruction: str
    def __init__(self, frames: _Optional[_Iterable[_Union[Image, _Mapping]]] = ..., instruction: _Optional[str] = ...) -> None: ...

class ScoreTrajectoryRequest(_message.Message):
    __slots__ = ("trajectories", "head", "num_frames")
    TRAJECTORIES_FIELD_NUMBER: _ClassVar[int]
    HEAD_FIELD_NUMBER: _ClassVar[int]
    NUM_FRAMES_FIELD_NUMBER: _ClassVar[int]
    trajectories: _containers.RepeatedCompositeFieldContainer[Trajectory]
    head: str
    num_frames: int
    def __init__(self, trajectories: _Optional[_Iterable[_Union[Trajectory, _Mapping]]] = ..., head: _Optional[str] = ..., num_frames: _Optional[int] = ...) -> None: ...

class ScoreTrajectoryResponse(_message.Message):
    __slots__ = ("rewards", "normalized")
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    NORMALIZED_FIELD_NUMBER: _ClassVar[int]
    rewards: _containers.RepeatedScalarFieldContainer[float]
    normalized: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, rewards: _Optional[_Iterable[float]] = ..., normalized: _Optional[_Iterable[float]] = ...) -> None: ...
