"""The Lumistage studio: the Qt application that drives the pipeline step by step."""
