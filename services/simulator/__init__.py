"""The simulator service: robosuite tasks, scripted experts, demonstrations and the FastAPI server."""
