"""The live dashboard of ``flexfence run`` and the review of its recordings (Thesis 4.2, 7.2).

A web page served by a process of its own beside the run (docs/dashboard.md): each camera's
processing steps as switchable layers, a 3-D view of the cell in the robot frame,
the status, the operator's controls behind a token, and the same page over an
MCAP recording with a timeline of its stops (``flexfence review``).
"""
