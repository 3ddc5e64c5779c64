"""The course's data: SE(2) poses and their algebra (se2), the pose graph (graph), reading and writing g2o and
TORO files (io), the real maps and where they are found (datasets), generated graphs with known ground truth
(synthetic) and the error measures against it (metrics). Nothing here knows about solving: these modules import
only each other, and every other sub-package builds on them.
"""
