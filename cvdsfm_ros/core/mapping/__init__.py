"""Incremental mapping with cross-view priors on GTSAM iSAM2 (ROS-free)."""

from cvdsfm_ros.core.mapping.config import MapperConfig
from cvdsfm_ros.core.mapping.incremental import (ImageObservation, Mapper, PoseResult,
                                                 PriorObservation, StepResult)

__all__ = ['Mapper', 'MapperConfig', 'ImageObservation', 'PriorObservation', 'PoseResult',
           'StepResult']
