"""Every figure and animation; the only subpackage that imports matplotlib's pyplot."""
