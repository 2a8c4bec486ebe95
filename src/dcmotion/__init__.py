"""dcmotion: DC-Motion text-to-motion and the reference HumanML3D representation."""
__version__ = "0.1.0"
