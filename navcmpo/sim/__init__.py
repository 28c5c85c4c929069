"""PyBullet world: scene families, geometry (occupancy, ESDF, geodesics), robots, camera,
the privileged expert, the tracking controller and the gymnasium `NavEnv`.

Modules import PyBullet only inside `navcmpo.sim.camera.Renderer`, so scenes and
geometry work without it.
"""
