"""Incremental mapping with cross-view priors on GTSAM iSAM2 (ROS-free)."""

from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.mapper import Mapper
from cvdsfm_ros.core.mapping.state import (ImageObservation, ImageState, PoseResult,
                                           PriorObservation, StepResult)

__all__ = ['Mapper', 'MapperConfig', 'ImageObservation', 'ImageState', 'PriorObservation',
           'PoseResult', 'StepResult']
