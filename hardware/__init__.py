"""The car: the real PiCar-V drivers and the simulated car, behind the same interfaces."""
