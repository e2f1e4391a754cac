"""Manipulation under MuJoCo physics: tasks, the scripted expert, demonstrations, episodes."""
