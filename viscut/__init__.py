"""viscut: vision-based cutting control of deformable objects.

Reproduces and extends Yang, Wang, Chen, Wang, "Vision-Based Cutting Control of Deformable
Objects", IEEE RCAR 2016. See DESIGN.md for the blocks and the data flow.
"""

__version__ = "0.1.0"
