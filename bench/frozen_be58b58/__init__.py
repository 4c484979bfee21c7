"""A frozen copy of the certificate as it was at commit be58b58 (the first release of the
suite), for ``bench/bench_certificate.py`` only: each speed figure is printed beside this
code's figure measured in the same run. Not part of the suite; do not edit (it is the
reference). ``git show be58b58:ros_ws/src/inv_admission/inv_admission/{certificate,_scan,
_voltage}.py`` with the relative imports renamed and mode paper removed.
"""
