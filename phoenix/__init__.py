"""Phoenix shared library: the motion vocabulary, annotation, wire schemas and dataset I/O.

Everything that more than one service needs lives here; services never import each other.
"""

__version__ = "0.1.0"
