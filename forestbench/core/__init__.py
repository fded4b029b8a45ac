"""The ground every other part of forestbench stands on; it imports nothing else of the project.

``conventions`` (pose directions, NED <-> OpenCV, dtypes, label values), ``errors`` (the exception
hierarchy), ``cache`` (config hashes, atomic writes, the HDF5 item store), ``config`` (TOML),
``registry`` (the small registry class, ``--set`` parsing, strict config merge), ``types`` (View,
Features, Matches), ``geometry`` (projection, depth sampling, homography warps), ``textio`` (numeric
text files), ``stopping`` (SIGTERM / Ctrl-C: stop after the item in flight), ``palette`` (a method's
colour in every figure, from its name).
"""
