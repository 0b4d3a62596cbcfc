# fuse_bag --params example: the fusion parameters (FusionParams in virtual_gyro/core/fusion_params.py).
# The same names as the filter block of fusion_node's config/virtual_gyro.yaml. SI units unless the key
# carries a unit suffix from virtual_gyro/core/units.py (e.g. common_mode_bias_stddev_deg_per_h: 0.5).
# A ROS-style file (node: {ros__parameters: {...}}) is accepted too; only these keys are read from it.
# omega_noise_density: 0.001      # rad/s^2/sqrt(Hz): the rate's own random walk; unset = 1e-3 beside the motion states,
                                  #   0.1 with rate_model: random_walk (fuse_bag predict prints bandwidth and lag)
output_mode: reference            # reference = one estimate per sample of reference_sensor; rate = estimates on the grid k/output_rate_hz
reference_sensor: 0               # index into the calibration's sensors (output_mode: reference)
output_rate_hz: 100.0             # Hz, body clock (output_mode: rate)
# common_mode_bias_stddev: 0.0    # rad/s added to angular_velocity_covariance for the unobservable common-mode bias;
                                  #   unset = the virtual gyro's predicted bias instability from the calibration;
                                  #   0 for a downstream estimator with its own gyro-bias state
model_mode: reduced               # reduced = observable state (default); paper = the paper's state (its covariance grows without bound)
# initial_bias_stddev_deg_per_s: 3.0  # deg/s: turn-on bias prior, each sensor's offset the calibrated bias does not remove
                                  #   (a new power-up); unset = the spread of the calibrated biases, 3 deg/s without biases
initial_rate_stddev: 1.0          # rad/s: prior standard deviation of the rate state
fold_bias_instability: true       # fold the calibrated bias instability B and rate ramp R into each bias random walk (core/model.py)
# accel_noise_density: 0.002      # m/s^2/sqrt(Hz) for sensors whose calibration has no accelerometer noise density; unset = 2e-3
fast_path: true                   # frozen periodic gains once P has converged (exact to rounding; left wherever the pattern changes)
fast_path_tol: 1.0e-5             # relative distance of P to its periodic fixed point before the fast path is entered
                                  #   (measured effect: ~1e-17 rad/s on ω, ~1e-14 rad/s on the biases)
batch_synchronous: true           # samples with the same body stamp form one stacked update (the same estimate, fewer operations)
smooth_omega_noise_density: 0.01  # rad/s^2/sqrt(Hz): the rate state's noise in the offline RTS smoother (fuse_bag --smooth,
                                  #   rate_model: random_walk only; the motion models smooth with the filter's own model)
use_white_correlation: true       # stacked updates use the calibration's white-noise cross-correlation (correlation.gyro_white)
pool_noise_estimates: true        # shrink the identified noise terms toward the array's common value as far as the fits' 95% intervals explain their spread (core/calibration.py)
rate_model: jerk                  # jerk = rate, angular acceleration and jerk states (default: uses every sensor's samples in
                                  #   motion); acceleration = rate and angular acceleration; random_walk = the paper's rate state
# snap_noise_density: 100.0       # rad/s^4/sqrt(Hz): fixed drive of the jerk state; unset = the adaptive bandwidth (docs/theory.md)
# jerk_noise_density: 1.0         # rad/s^3/sqrt(Hz): fixed drive of the angular acceleration (rate_model: acceleration); unset = adaptive
# motion_noise_range: [0.01, 10000.0]  # [min, max] of the adaptive drive density; unset = the rate model's default
bandwidth_time_constant_s: 0.2    # s: window of the adaptive bandwidth's likelihood scores
bandwidth_step_s: 0.01            # s: grid of its decisions (body clock)
# stamp_jitter_s: 0.0005          # s: header-stamp jitter of every sensor; unset = estimated from each sensor's stamps
output_delay_s: 0.0               # s: the estimate for t - delay with every sample up to t (fixed-lag smoother); 0 = causal
initial_accel_stddev: 10.0        # rad/s^2: prior standard deviation of the angular-acceleration state
# time_offsets_s: [0.0, 0.0]      # s per sensor: override the calibration's time offsets (header stamp + offset = body time)
# rotations: [1, 0, 0, 0, 1, 0, 0, 0]  # [w, x, y, z] per sensor, flattened: override the calibration's mountings (TF body -> sensor)
# Fault detection and isolation (virtual_gyro/core/faults.py): each sample is tested against the other sensors
# (leave-one-out residual, χ² with 3 dof against the calibrated noise) before it reaches the filter.
fault_detection: true                 # false = no screening (NaN/Inf samples are still dropped)
fault_false_alarm_probability: 1.0e-9 # per sample and test: the χ²(3) threshold (44.8); measured: 0 false
                                      #   exclusions in 1 h of clean 4 × 400 Hz and 16 × 100 Hz data (bench/faults.py)
fault_window_samples: 100             # samples of the sensor: the bias-step window W (also the spike-count window)
fault_baseline_s: 60.0                # s: the residual baseline (exponential mean; frozen while a sensor is out)
fault_spike_count: 3                  # rejected spikes within W samples that exclude the sensor
fault_stuck_samples: 0                # identical consecutive readings that exclude; 0 = from the calibrated quantization (>= 10)
fault_saturation_samples: 5           # consecutive readings at ±gyro_range_rad_s (or NaN/Inf) that exclude
fault_readmit_samples: 200            # hysteresis: consecutive consistent samples before a sensor is taken back
fault_readmit_probability: 0.01       # the window statistic must stay below χ²(3) at this tail to count as consistent
fault_max_angular_accel: 10.0         # rad/s^2: motion allowance between samples of different stamps (asynchronous arrays)
fault_scale_factor_tolerance: 0.02    # residual allowed per rad/s of rate: scale-factor and axis differences (2%); from the calibration's gain_residual when it has one
fault_timing_tolerance_s: 0.002       # s: residual allowed per rad/s^2: lag and bandwidth differences between the gyros
# gyro_range_rad_s: 34.9              # rad/s: the gyro's full scale (±2000 °/s); readings at ±range are saturated; unset = no check
reset_on_backwards_s: 1.0             # s: a stamp this far behind the last one (restarted bag / sim time) resets the filter
