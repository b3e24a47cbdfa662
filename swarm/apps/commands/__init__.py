"""The commands of `swarm`, by group; swarm.apps.cli assembles them into one app."""
