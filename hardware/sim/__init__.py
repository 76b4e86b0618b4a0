"""The simulated car: a world of cardboard QR landmarks, a bicycle-model drive with actuator lag
and noise, a camera that renders the codes from the true pose, and a clock that runs in real time
or as fast as possible. See ``hardware/sim/README.md``.

The public entry point is :func:`hardware.sim.car.make_sim_car`.
"""
