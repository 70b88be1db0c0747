"""Reusable Qt widgets that show pipeline data. They never import the app."""
