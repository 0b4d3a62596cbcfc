# fusion_node parameters (ros2 run virtual_gyro fusion_node --ros-args --params-file THIS_FILE).
# '/**' applies them to the node whatever its name or namespace. SI units unless a key says otherwise.
# The filter parameters (second block) have the same names as in fuse_bag's --params file
# (FusionParams in virtual_gyro/core/fusion_params.py); they may also be given with a unit suffix from
# virtual_gyro/core/units.py, e.g. common_mode_bias_stddev_deg_per_h: 0.5.
/**:
  ros__parameters:
    # ---- inputs and outputs (read-only once the node runs)
    calibration_file: ''            # calibration YAML from calibration_node (noise, mounting, time offsets); required
    input_topics: ['']              # sensor_msgs/Imu topics, one per calibration sensor, matched by name; [''] = the calibration's topics
    qos: sensor_data                # input and output QoS: sensor_data (best effort, REP 2003) or reliable (bag replay without loss)
    qos_depth: 50                   # history depth of each input subscription (messages; 50 = 125 ms at 400 Hz: a pause of the
                                    #   node's thread (a host hiccup) loses nothing; sensor_data's own 5 would lose all but 12.5 ms)
    frame_id: base_link             # header.frame_id of virtual_gyro/imu: the body frame the calibration rotations refer to
    # ---- time alignment
    max_latency_s: 0.05             # s of stamp time the reorder buffer waits for a slow sensor; a message later than that is dropped and counted
    sensor_timeout_s: 0.5           # s on the node clock without a message before a sensor is excluded (stale); it is taken back when it returns
    publish_ahead: true             # publish each output when the sample that defines it arrives (not waiting for slower sensors); false = once every sensor has passed it (the numbers of fuse_bag in stamp order)
    # (a backwards jump of the stamps is reset_on_backwards_s, in the filter block below)
    # ---- outputs
    bias_publish_rate_hz: 10.0      # Hz (stamp time) of virtual_gyro/bias/<sensor name> (Vector3Stamped, rad/s, sensor frame); 0 = with every estimate
    # ---- zero-rate update (common-mode bias; see the services ~/zero_rate_update and ~/save_bias)
    zero_rate_window_s: 2.0         # s of fused output averaged when ~/zero_rate_update is called (the platform must be still over it)
    zero_rate_auto: false           # true: re-estimate the common-mode bias every second whenever the last window looks still
    zero_rate_still_threshold_rad_s: 0.005  # rad/s: the window counts as still if the std of the fused rate is below this on every axis
    executor: auto                  # events = rclpy.experimental.EventsExecutor (C++ event loop: ~3x less CPU per message); single_threaded = rclpy's SingleThreadedExecutor; auto = events, or single_threaded with use_sim_time (the EventsExecutor's timers misfire on /clock), switching to single_threaded when the input overruns the node (in 5 of 6 s its thread hardly idles, >= 90% running or runnable, and > 25% of the messages are lost: the EventsExecutor's event queue grows without bound then) (read-only)
    # ---- the filter (FusionParams; the same keys and defaults as config/fusion.yaml for fuse_bag --params;
    #      validated by FusionParams.from_dict; a change at runtime restarts the filter)
    # omega_noise_density: 0.001    # rad/s^2/sqrt(Hz): the rate's own random walk; unset = 1e-3 beside the motion states (rate_model jerk or acceleration), 0.1 for random_walk
    output_mode: reference          # reference = one estimate per sample of reference_sensor; rate = estimates on the grid k/output_rate_hz
    reference_sensor: 0             # index into the calibration's sensors (output_mode: reference)
    output_rate_hz: 100.0           # Hz, body clock (output_mode: rate)
    # common_mode_bias_stddev: 0.0  # rad/s added to angular_velocity_covariance for the unobservable common-mode bias; unset = from the calibration
    model_mode: reduced             # reduced = observable state (default); paper = the paper's state (its covariance grows without bound)
    # initial_bias_stddev_deg_per_s: 3.0  # deg/s: turn-on bias prior, each sensor's offset the calibrated bias does not remove (a new power-up); unset = the spread of the calibrated biases, 3 deg/s without biases
    initial_rate_stddev: 1.0        # rad/s: prior standard deviation of the rate state
    fold_bias_instability: true     # fold the calibrated bias instability B and rate ramp R into each bias random walk (core/model.py)
    # accel_noise_density: 0.002    # m/s^2/sqrt(Hz) for sensors whose calibration has none; unset = 2e-3
    fast_path: true                 # frozen periodic gains once P has converged (exact to rounding)
    fast_path_tol: 1.0e-5           # relative distance of P to its periodic fixed point before the fast path is entered
    batch_synchronous: true         # samples with the same body stamp form one stacked update
    use_white_correlation: true     # stacked updates use the calibration's white-noise cross-correlation
    pool_noise_estimates: true      # shrink the identified noise terms toward the array's common value as far as the fits' 95% intervals explain their spread (core/calibration.py)
    rate_model: jerk                # jerk = rate, angular acceleration and jerk states (default); acceleration = rate and angular acceleration; random_walk = the paper's rate state
    # snap_noise_density: 100.0     # rad/s^4/sqrt(Hz): fixed drive of the jerk state (rate_model: jerk); unset = adaptive bandwidth
    # jerk_noise_density: 1.0       # rad/s^3/sqrt(Hz): fixed drive of the angular-acceleration state (rate_model: acceleration); unset = adaptive bandwidth
    # motion_noise_range: [0.01, 10000.0]  # [min, max] of the adaptive drive density; unset = [0.01, 1e4] (jerk), [0.001, 1000] (acceleration)
    bandwidth_time_constant_s: 0.2  # s: window of the adaptive bandwidth's likelihood scores (it switches at a likelihood ratio of 100 over it)
    bandwidth_step_s: 0.01          # s: grid of the adaptive bandwidth's decisions (body clock)
    # stamp_jitter_s: 0.0005        # s: header-stamp jitter of every sensor (its rate error alpha * dt is in the model); unset = estimated from each sensor's stamps
    output_delay_s: 0.0             # s: publish the estimate for t - delay with every sample up to t (fixed-lag smoother); 0 = causal
    initial_accel_stddev: 10.0      # rad/s^2: prior standard deviation of the angular-acceleration state (the jerk state: that at 10 Hz)
    smooth_omega_noise_density: 0.01  # rad/s^2/sqrt(Hz): offline RTS smoother with rate_model random_walk only (fuse_bag --smooth); unused live
    # time_offsets_s: [0.0, 0.005]  # s per sensor (floats, calibration order): override the calibration's time offsets; unset = the calibration's
    # rotations: [1.0, 0.0, 0.0, 0.0, 0.7071, 0.0, 0.0, 0.7071]  # [w, x, y, z] per sensor, flattened (4N floats): override the mountings; unset = the calibration's
    # -- fault detection and isolation (core/faults.py; the same decisions offline and live; isolation needs >= 3 active sensors)
    fault_detection: true           # screen every sample against the others (leave-one-out residual) before the filter
    fault_false_alarm_probability: 1.0e-9  # per sample and test: sets the chi-square(3) thresholds
    fault_window_samples: 100       # samples of a sensor in the bias-step/ramp test window W
    fault_baseline_s: 60.0          # s: exponential baseline of each sensor's residual
    fault_spike_count: 3            # rejected spikes within fault_window_samples that exclude the sensor
    fault_stuck_samples: 0          # identical consecutive readings that exclude it; 0 = from the calibrated quantization (>= 10)
    fault_saturation_samples: 5     # consecutive saturated readings that exclude it
    fault_readmit_samples: 200      # consecutive consistent samples before an excluded sensor is taken back (hysteresis)
    fault_readmit_probability: 0.01 # the readmission test's chi-square(3) tail
    fault_max_angular_accel: 10.0   # rad/s^2: motion allowance between asynchronous samples in the residual
    fault_scale_factor_tolerance: 0.02  # residual allowed per rad/s of rate (scale-factor and axis differences between the gyros); derived from the calibration's gain_residual when it has one
    fault_timing_tolerance_s: 0.002 # s: residual allowed per rad/s^2 of angular acceleration (lag/bandwidth differences)
    # gyro_range_rad_s: 34.9        # rad/s: readings at +/- range are saturated; unset = no saturation check
    reset_on_backwards_s: 1.0       # s: a stamp this far behind its sensor's latest is a backwards time jump: the filter resets (must be > max_latency_s)
