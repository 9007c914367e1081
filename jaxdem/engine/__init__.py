"""Scene → step → chunked scan: the simulation engine."""
from jaxdem.engine.runner import RunOutput, SimulationError, run
from jaxdem.engine.scene import Capillary, Material, Scene, Segment, Triangle, Wall, make_scene
from jaxdem.engine.state import Control, Features, Params, State

__all__ = ["Capillary", "Control", "Features", "Material", "Params", "RunOutput", "Scene", "Segment", "SimulationError", "State", "Triangle", "Wall",
           "make_scene", "run"]
