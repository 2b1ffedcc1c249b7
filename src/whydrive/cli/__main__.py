from whydrive.cli import app

app()
