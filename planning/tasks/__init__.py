"""Tasks built on the planning core (the valve task)."""
