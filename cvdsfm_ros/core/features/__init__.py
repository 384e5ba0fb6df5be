"""Feature front end: local features (DISK, ALIKED, SIFT, XFeat), matching, verification.

>>> pipe = get_pipeline('sift+nn', FeatureConfig(max_keypoints=1024))  # doctest: +SKIP
>>> m = pipe.match(pipe.extract(img_a), pipe.extract(img_b))            # doctest: +SKIP
"""

from typing import Any

from cvdsfm_ros.core.features.config import FeatureConfig, PairConfig
from cvdsfm_ros.core.features.types import (FeatureError, Features, ImageFormatError, Matches,
                                            WeightsError)

_FROM_REGISTRY = ('DEFAULT_PRESET', 'EXTRACTORS', 'MATCHERS', 'PRESETS', 'Pipeline',
                  'get_pipeline')


def __getattr__(name: str) -> Any:
    """Import the registry (and with it torch) on first use, not with every submodule."""
    if name in _FROM_REGISTRY:
        from cvdsfm_ros.core.features import registry
        return getattr(registry, name)
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


__all__ = ['DEFAULT_PRESET', 'EXTRACTORS', 'FeatureConfig', 'FeatureError', 'Features',
           'ImageFormatError', 'MATCHERS', 'Matches', 'PRESETS', 'PairConfig', 'Pipeline',
           'WeightsError', 'get_pipeline']
