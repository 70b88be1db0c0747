"""SVBRDF maps: the maps folder format (``svbrdf``), rendering them under new lights and
views (``render``) and image metrics against a reference (``metrics``). See docs/maps.md.
"""
