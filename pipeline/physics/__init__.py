"""The physics of the rig: LED geometry (``rig``, ``rig_presets``), the BRDF (``brdf``),
lumitexel rendering (``lumitexel``), training-sample synthesis (``synthesis``) and
pictures of the unfolded LED layout (``layout_image``). See docs/conventions.md.
"""
