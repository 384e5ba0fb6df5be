"""Feature front end: local features (DISK, ALIKED, SIFT, XFeat), matching, verification.

>>> pipe = get_pipeline('sift+nn', FeatureConfig(max_keypoints=1024))  # doctest: +SKIP
>>> m = pipe.match(pipe.extract(img_a), pipe.extract(img_b))            # doctest: +SKIP
"""

from cvdsfm_ros.core.features.config import FeatureConfig, PairConfig
from cvdsfm_ros.core.features.registry import (DEFAULT_PRESET, EXTRACTORS, MATCHERS, PRESETS,
                                               Pipeline, get_pipeline)
from cvdsfm_ros.core.features.types import (FeatureError, Features, ImageFormatError, Matches,
                                            WeightsError)

__all__ = ['DEFAULT_PRESET', 'EXTRACTORS', 'FeatureConfig', 'FeatureError', 'Features',
           'ImageFormatError', 'MATCHERS', 'Matches', 'PRESETS', 'PairConfig', 'Pipeline',
           'WeightsError', 'get_pipeline']
