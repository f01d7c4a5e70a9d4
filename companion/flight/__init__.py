"""The companion's flight loop in named parts, so that one tick reads link -> estimate -> decide -> solve -> send
-> log.

``companion.Companion`` is the orchestrator (and the public API: ``Companion``, ``CompanionOptions``,
``run_companion``); the parts it wires together, each owning its state:

* ``status.VehicleStatus``: what the autopilot says (armed, mode, landed state, stamps, the link);
* ``estimate.StateEstimate`` and ``intake.MeasurementIntake``: the EKF and the measurements into it;
* ``inputs.EkfInputModel``: what enters the EKF's eq. 1 for a setpoint sent;
* ``ticks``: the tick source, lockstep markers or the wall clock;
* ``faults.FaultSupervisor``: stale state, divergence, hand-over, recovery and resume;
* ``prearm.Prearm``, ``track.Tracker``, ``setpoints.Setpoints``, ``setup.AutopilotSetup``: arming, tracking the
  mission, the one way out to the autopilot, and what is done at connect and at the end;
* ``outcome``: the phase and the ``FlightEnd`` that decides the exit code; ``log`` and ``progress``: the run
  log and the terminal.
"""
