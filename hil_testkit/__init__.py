"""Test harnesses of ehs-hil: the fuzzer, the fault lab, the bus observer.

Imported by tests/ and tools/ only (tests/test_architecture.py checks it); not part of the
wheel. It may import ehs_hil and sim_target.
"""
