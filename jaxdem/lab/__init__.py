"""The periodic-cell laboratory: samples, preparation and test protocols (paper §3–§4)."""
from jaxdem.lab.sample import generate_sample

__all__ = ["generate_sample"]
