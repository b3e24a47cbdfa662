from swarm.cli import app

app()
