"""The Lumistage studio and command line."""
