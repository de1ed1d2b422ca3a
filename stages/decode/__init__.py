"""The ``decode`` stage: recordings (MCAP, ROS 1/2 bags, NoMaD processed
folders, RECON HDF5) -> the frames artifact."""

from stages.decode.config import DecodeConfig
from stages.decode.stage import DecodeStage

__all__ = ["DecodeConfig", "DecodeStage"]
