"""The benchmarks behind ``beaconloc bench``, one module per benchmark (``bench pf`` is
``pf.py``), with what they share in ``common.py``. Commands and libraries never import them."""
