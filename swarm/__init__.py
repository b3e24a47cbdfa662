"""swarm: an emulator for leader-follower formation control with constructive barrier feedback."""

__version__ = "0.1.0"
