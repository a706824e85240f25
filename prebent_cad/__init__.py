"""prebent-cad: standardized pre-bent spinal rods from CT scans of rods used in past surgeries."""

__version__ = "0.1.0"
