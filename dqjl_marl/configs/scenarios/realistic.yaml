# `paper` with IDM car-following and gap-checked pull-overs: closer to what SUMO does (docs/model.md §9).
# Results are always reported for `paper`, and for `realistic` beside it. Every key is required.
name: realistic
road_length: 150.0        # L [m], two-lane study segment
dt: 0.2                   # step [s]
max_vehicles: 20          # K slots (observation rows)
safety_gap: 0.2           # d [m]; follower front + d > leader rear is a collision
initial_gap: 2.0          # g0 [m]; minimum gap at t = 0 (also room for the EMV at x = 0)
reaction_mean: 2.3        # mean perception-reaction time [s]; Geometric(p = dt / 2.3)
decel_noise_lane0: 0.8    # sigma_0 [m/s^2], pull-over (lane 0)
decel_noise_lane1: 0.5    # sigma_1 [m/s^2], brake to stop (lane 1)
length_min: 4.0           # vehicle length ~ U(4.0, 5.5) [m]
length_max: 5.5
decel_mean: 3.5           # b* ~ N(3.5, 1.0) [m/s^2], redrawn until inside [1.0, 6.0]
decel_std: 1.0
decel_min: 1.0
decel_max: 6.0
n_min: 4                  # training distribution: n ~ UniformInt[4, 20]
n_max: 20
speed_min: 2.0            # training distribution: v_b ~ U[2, 9] [m/s]
speed_max: 9.0
max_steps: null           # null: the paper's bound T_max = ceil(L / (v_b dt))
lane0_reward: -1.0        # reward per on-segment lane-0 vehicle per step
collision_reward: -2000.0 # reward of a step with a collision (replaces the lane-0 term)
terminate_on_collision: true  # end the episode (terminated) at the first collision
car_following: idm        # IDM behind the same-lane leader (docs/model.md §4.3)
idm_accel: 1.5            # IDM a [m/s^2] (used when car_following: idm)
idm_min_gap: 1.0          # IDM s0 [m]
idm_headway: 1.0          # IDM T [s]
idm_max_decel: 9.0        # IDM deceleration cap [m/s^2]
pullover_requires_gap: true   # wait for a gap >= d in lane 1
emv_max_speed: 10.0       # EMV top speed [m/s] (the paper's SUMO setting)
emv_length: 6.5           # EMV length [m]
emv_accel: 2.5            # EMV IDM a [m/s^2]
emv_decel: 4.5            # EMV IDM b [m/s^2]
emv_min_gap: 2.0          # EMV IDM s0 [m]
emv_headway: 1.0          # EMV IDM T [s]
siren_range: 25.0         # R_s [m]: siren instructs vehicles whose rear is within this of the EMV
rho: 1.0                  # connectivity penetration rate in [0, 1] (the paper: 1, all connected)
