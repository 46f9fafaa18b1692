"""Physics-simulated RGB-D generator: procedural robot, MuJoCo drops, camera paths,
sensor noise, shading and BOP scene writing (``selfpose synth``)."""

from selfpose.sim.preview import contact_sheet

__all__ = ["contact_sheet"]
