# The environment (atc_torchrl/envs/config.py documents every field).
backend: vector         # vector (fast, batched) or bluesky (BlueSky flies it; one episode per worker process)
case: A                 # A, B, C, D, or a path to a sector YAML file; `+case=X` sets it too
aircraft: 30
step_s: 12.0
arrival_min_s: 180.0
arrival_max_s: 360.0
goal_radius_nm: 5.0
los_nm: 3.0
los_mode: continuous    # or instant_relevant (the authors' convention)
on_los: remove          # or continue
max_intruders: 20
performance: legacy     # or openap
dynamics: {}            # overrides of the performance model's constants, e.g. {accel_ms2: 0.4}
compile: auto           # torch.compile the simulator's hot path: auto = when a process runs >= 16 episodes
reward: {alpha: 0.1, delta: 0.05, psi: 0.001, radius_nm: 10.0}
selection: {radius_nm: 10.0, same_route_max: null, range_nm: null}
bluesky: {dt_s: 1.0, workdir: null}   # BlueSky backend: its integration step (s), its work directory
