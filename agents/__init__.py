"""The agent role and the paper's control law."""
