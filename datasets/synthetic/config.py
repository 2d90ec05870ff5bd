"""Config of the synthetic scenes: defined in ``datasets.config`` (light to import, no open3d) as
``DatasetsConfig.synthetic``; re-exported here."""

from datasets.config import SyntheticConfig

__all__ = ["SyntheticConfig"]
