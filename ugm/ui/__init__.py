"""The operator's web page (``ugm ui``): viser scene + controls over :class:`ugm.ui.session.OperatorSession`."""

from .app import OperatorUI, UiError
from .session import OperatorError, OperatorSession, SnapView

__all__ = ["OperatorUI", "UiError", "OperatorSession", "OperatorError", "SnapView"]
