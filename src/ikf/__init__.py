"""ikf: indirect Kalman filtering for low-cost range sensors plus odometry.

The importable packages follow the data flow: ``models`` (sensor, noise table, rig),
``estimation`` (noise models, the filter, metrics, analysis), ``cosim`` (FMUs and the
co-simulation master) and ``reports`` (figures and the PDF). This package holds what
they share (errors, input checks, file formats) and the command line.
"""

__version__ = "0.1.0"
