"""The world role: dynamics and sensing."""
