"""ugm.service: the FastAPI app behind ``ugm serve`` (operator alignment calls, planning with confirm-then-execute,
execution-monitor sessions) and its hardening (API key, limits, audit log, metrics, graceful shutdown).

Light on import: FastAPI and the capability packages load when the app is built.
"""
