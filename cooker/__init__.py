"""Himalaya Cooker: glTF 2.0 in, one memory-mappable ray-tracing scene file out."""

__version__ = "0.1.0"
