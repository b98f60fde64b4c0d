"""ehs-hil: hardware-in-the-loop bridge over CAN for electro-hydraulic servo axes."""

__version__ = "0.1.0"
