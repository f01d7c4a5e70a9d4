"""Trajectory control: the controllers, their registry, the fallback chain and which one flies when.

``types`` holds the ``Controller`` protocol and its data (MpcConfig, ReferenceWindow, ControlOutput);
``registry`` the controller kinds by name (``controller_kind``, ``build_controller``, ``kinds``); ``lmpc`` and
``nmpc`` the paper's two, ``template`` the one to copy (docs/controllers.md); ``config`` turns a mission's
controller block into an MpcConfig; ``fallback`` wraps every flown controller; ``selection`` picks the kind per
flight or per recipe segment; ``closed_loop`` flies one in process for tests and benchmarks.
"""
