"""rlcnn: the RL-CNN collision localizer (Rust engine, CPU and GPU) for Python.

Windows are numpy arrays of IMU samples in recorded units: ``[N, 400, 6]``
(or one ``[400, 6]``), axes ax, ay, az, gx, gy, gz, 30 samples before the
collision onset and 370 from it, float32 (read without a copy when
C-contiguous and aligned) or float64, in any layout numpy hands over (other
layouts are copied C-ordered first; ``MemoryError`` when that copy does not
fit). Regions are numbered 0 (R1) to 7 (R8). No call raises
``PanicException``.
"""
from typing import Optional, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

class RlcnnError(Exception):
    """Any error rlcnn reports."""

class WeightsError(RlcnnError):
    """A weights file that cannot be used (missing, corrupt, invalid)."""

class InputError(RlcnnError):
    """A recording or windows file that cannot be read."""

class DeviceError(RlcnnError):
    """The GPU failed, timed out, was lost, or none was found."""

class Answers(TypedDict):
    p_upper: npt.NDArray[np.float32]
    half: npt.NDArray[np.str_]
    leaf_probs: npt.NDArray[np.float32]
    region: npt.NDArray[np.int64]
    p_region: npt.NDArray[np.float32]
    group: npt.NDArray[np.int64]
    group_name: npt.NDArray[np.str_]
    p_group: npt.NDArray[np.float32]
    region_name: npt.NDArray[np.str_]
    reason: npt.NDArray[np.str_]

class LayoutGroup(TypedDict):
    name: str
    regions: list[str]

class Layout(TypedDict):
    name: str
    groups: list[LayoutGroup]
    group_names: list[str]
    region_names: list[str]
    shape: list[int]

class Event:
    """One collision the monitor found."""

    onset_sample: int
    onset_time_s: float
    region: Optional[int]
    region_name: Optional[str]
    p_region: Optional[float]
    group: Optional[int]
    group_name: Optional[str]
    p_upper: Optional[float]
    reason: str
    decision_latency_ms: Optional[float]

class Monitor:
    """IMU samples in, collision events out."""

    samples_pushed: int
    def push(self, samples: npt.ArrayLike) -> list[Event]:
        """Pushes ``[M, 6]`` samples; returns the collisions whose answers are
        ready. ``ValueError`` after ``finish``."""
    def wait(self, timeout_s: float = 10.0) -> list[Event]:
        """Waits up to ``timeout_s`` (0 to 86400; else ``ValueError``) for the
        localizations still running and returns their collisions."""
    def finish(self, timeout_s: float = 10.0) -> list[Event]:
        """Ends the stream: returns every collision not yet returned, one the
        end cut short with reason "... too close to the end ...", one still
        being localized after ``timeout_s`` with "localization failed: ...".
        ``push`` raises ``ValueError`` after it."""

class Localizer:
    """Validates, normalizes (as the weights' metadata says) and localizes windows."""

    backend: str
    layout: Layout
    """The port layout: groups and their regions, named; ``region_names``
    in global order (an answer's ``region`` indexes it)."""
    def __init__(
        self,
        weights_path: str,
        backend: str = "auto",
        precision: str = "f32",
        adapter: Optional[str] = None,
        max_batch: Optional[int] = None,
        threads: Optional[int] = None,
    ) -> None:
        """Loads the weights; ``backend`` is "auto", "cpu", "gpu" or "reference",
        ``precision`` "f32", "f16" or "int8". ``threads``: None or 0 is every
        core; at most 4 per core (at least 8), else ``ValueError``."""
    def localize(self, x: npt.ArrayLike) -> Union[Answers, dict]:
        """Localizes ``[N, 400, 6]`` windows (or one ``[400, 6]``, returning
        scalars). ``half``/``group_name`` name the group, ``region_name`` the
        region, from the layout; ``leaf_probs`` has a column per region of
        the largest group (4 in the paper's layout; NaN past a smaller
        group's). Rejected windows have region and group -1, NaN
        probabilities, half "" and the reason; scored ones reason "". The
        GIL is released meanwhile."""
    def monitor(self, inline: bool = False) -> Monitor:
        """A collision monitor on this localizer (``inline``: localize in the
        push that completes a window instead of on the monitor's thread)."""

def segment(
    recording_path: str, pre_trigger_samples: int = 30, sample_rate_hz: float = 1500.0
) -> dict:
    """Detects the collisions of a CSV (or NPY [N, 6]) recording and cuts their
    windows: ``windows`` [K, 400, 6], ``onset_sample`` [K], ``reason`` [K]."""

def read_weights_metadata(path: str) -> dict:
    """The weights file's metadata: architecture, sample rate, window and
    pre-trigger lengths, axes, normalization, classes, bn_eps."""
