"""cvdsfm_ros: online multi-altitude camera localization after CVD-SfM.

The hand-written package shares its name with the interfaces that rosidl generates from msg/.
Both may be installed in different places (source tree, install tree); extending the package
path lets ``cvdsfm_ros.msg`` and ``cvdsfm_ros.core`` resolve wherever each of them lives.
"""

from pkgutil import extend_path

__path__ = extend_path(__path__, __name__)
__version__ = '0.1.0'
