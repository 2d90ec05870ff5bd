"""ugm: user-guided manipulation. CLI, config, service and the end-to-end pipeline."""

__version__ = "0.1.0"
