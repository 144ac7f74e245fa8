# Chain of masses joined by springs and dampers (paper eq. of motion); two masses by default.
name: msd_chain
integrator: verlet       # verlet | exact | legacy
mass: [1.0, 1.0]
damping: [0.1, 0.1]
stiffness: [1.0, 1.0]
init_position: [0.0, 0.0]
init_velocity: [0.0, 0.0]
dt: 0.01                 # substep length [s]
substeps: 120            # substeps per agent step (control held, clamped)
u_min: -1.0
u_max: 1.0
obs_noise_var: 1.0e-5    # observation noise variance
