"""Demonstration recording: streams at their native rates, a fixed-rate table, zarr replay buffer.

The runtime calls `Recorder` (see recorder.py and README.md); nothing here needs the
teleop runtime, a device or a display.
"""

from glovity.record.quality import QualityConfig
from glovity.record.recorder import EpisodeReport, Recorder, RecorderConfig, RecorderError, Stream
from glovity.record.schema import Field, StreamSchema
from glovity.record.store import Dataset, DatasetError

__all__ = [
    "Dataset",
    "DatasetError",
    "EpisodeReport",
    "Field",
    "QualityConfig",
    "Recorder",
    "RecorderConfig",
    "RecorderError",
    "Stream",
    "StreamSchema",
]
