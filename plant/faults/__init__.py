"""Fault injection in the plant: link, sensor, wind, motor and attitude-loop faults on the plant clock.

``config`` is the schema of the conditions' ``faults:`` list, ``schedule`` says which faults are active at
plant time t, ``link`` is the datagram shim, ``sensors`` filters sensor outputs, ``injector`` ties them to the
sim (docs/faults.md).
"""
