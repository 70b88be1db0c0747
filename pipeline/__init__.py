"""Lumistage's computing core: rig, physics, learning, devices and files. No GUI here."""
