"""solidray: volume, centre of mass and inertia of solids bounded by bicubic Bezier patches.

The ray/patch intersections come from a software model of the VLSI chip of
Pulleyblank and Kapenga ("A VLSI chip for ray tracing bicubic patches"), run in its
all-intersections mode.  See ``solidray.kernel`` for the chip, ``solidray.allhits`` for
casting many rays against many patches, ``solidray.grouping`` for entry/exit spans.
"""

__version__ = "0.1.0"
