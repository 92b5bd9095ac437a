"""Scattering by spheres: glare-point geometry (geometric optics), Lorenz-Mie and Debye series."""
