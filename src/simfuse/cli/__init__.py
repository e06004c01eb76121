"""The ``simfuse`` command-line tool (also ``python -m simfuse``).

::

    simfuse memory build    gt database (OpenPCDet / MMDetection3D) -> Object Memory directory
    simfuse memory inspect  summary of a saved memory (classes, points, similarity quantiles)
    simfuse memory calibrate  fit the verified gate's thresholds from labelled source frames
    simfuse memory set-classes  record the class names of a saved memory (manifest only)
    simfuse repair          ST3D ps_label_e{E}.pkl + scans -> repaired pkl + simfuse_e{E}.npz edit store
    simfuse report          paper Fig. 5 reliability table and repair metrics of a pseudo-label pkl vs GT
    simfuse demo            the whole method on the synthetic world, report.json + pictures

Every command's ``--help`` ends with an example. Errors are printed as one readable line
(``simfuse: error: ...``) with exit code 2; ``--quiet`` (before or after the command) turns
progress bars off.

>>> main(["demo", "--frames", "0"])
2
"""

from __future__ import annotations

from ._main import main
from ._parser import build_parser

__all__ = ["main", "build_parser"]
