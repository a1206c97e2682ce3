"""UltraHiT Console: simulation-first autonomous robotic ultrasound of the internal carotid artery."""
__version__ = "0.1.0"
