"""stlsynth: STL specifications to trained neural controllers with quantified risk."""

__version__ = "0.1.0"
