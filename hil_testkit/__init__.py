"""Test harnesses of ehs-hil: the fuzzer, the fault lab, the bus observer, the in-process
wiring of controller and virtual drive for links canopen and dbcmap.

Imported by tests/ and tools/ only (tests/test_architecture.py checks it); not part of the
wheel. It may import ehs_hil and sim_target.
"""
