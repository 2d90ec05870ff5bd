"""The operator's web page (``ugm ui``): viser scene + controls over :class:`ugm.ui.session.OperatorSession`."""

from .app import OperatorUI, UiError, is_loopback
from .session import OperatorError, OperatorSession, SnapView

__all__ = ["OperatorUI", "UiError", "is_loopback", "OperatorSession", "OperatorError", "SnapView"]
