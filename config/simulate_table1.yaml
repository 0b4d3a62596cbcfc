# simulate --config config/simulate_table1.yaml OUT
# Every setting of `simulate`, spelled out at its default: the paper's Table 1 array
# (Zhang et al. 2022): 16 static gyros, 100 Hz, 3600 s, N = 0.36 deg/sqrt(h), B = 7.5 deg/h,
# K = 27 deg/h/sqrt(h), R = 34 deg/h^2. `simulate OUT` with no config gives the same run.
#
# Units: a key without a unit suffix is SI (rad, rad/s, rad/s/sqrt(Hz), rad/s^2/sqrt(Hz), rad/s^2,
# m/s^2, s, Hz). A key ending in a unit (see virtual_gyro/core/units.py) is in that unit, e.g.
# noise_density_deg_per_sqrt_h or noise_density (SI) -- give one of the two. Per-axis terms take one
# number or a list [x, y, z]. Unknown keys are an error.

seed: 0                       # every random draw follows from it (--seed overrides)
sensor_count: 16              # number of gyros (--sensors overrides)
duration_s: 3600              # length of the run (--duration overrides)
start_time_s: 1700000000      # header stamp of the first sample (2023-11-14), s since the epoch
# truth_rate_hz: 100          # rate of /truth/imu; default: the fastest sensor's rate
gravity_m_per_s2: 9.80665     # specific force of a level static platform: +g on body z
random_walk_correlation: 0.0  # rho of the rate-random-walk drivers between sensors (paper eq. 13):
                              # one number, an N x N matrix, or {x: NxN, y: NxN, z: NxN}
parameter_spread: 0.0         # sensor-to-sensor spread of the noise terms (log-normal, relative);
                              # 0 = every sensor has exactly the values below

profile:                      # truth angular velocity of the body (--profile overrides)
  type: static                # static | dynamic | file
  rate_deg_per_h: [0, 0, 0]   # a constant body rate added to any profile (e.g. Earth rate)
  # type: dynamic             # a sum of sinusoids A sin(2 pi f t + phase) per body axis; without
  # components:               # `components` a default mix of 3-30 deg/s at 0.05-2 Hz is used
  #   - {axis: x, amplitude_deg_per_s: 20, frequency_hz: 0.1, phase_deg: 0}
  # type: file                # CSV with header t, wx, wy, wz (s, rad/s; or wx_deg_per_s ...),
  # file: profile.csv         # linearly interpolated; must cover the whole run

defaults:                     # every sensor starts from these; `sensors:` overrides per sensor
  rate_hz: 100                # own sample rate (--rate sets every sensor's)
  rotation: [1, 0, 0, 0]      # mounting quaternion [w, x, y, z], TF body -> sensor:
                              # omega_body = R(q) * y_sensor, so the sensor reads R(q)^T omega_body
  phase_s: 0.0                # true sampling instants: phase_s + k / rate_hz (body clock)
  time_offset_s: 0.0          # the sensor clock lags the body clock by this much:
                              # header stamp = true instant - time_offset_s (+ jitter)
  jitter_s: 0.0               # std of the Gaussian stamping error of each header stamp
  latency_s: 0.0              # bag log (receive) time = true instant + latency_s
  drop_probability: 0.0       # each message is lost independently with this probability
  gyro:                       # IEEE Std 952 terms, per axis, in the sensor frame
    quantization_arcsec: 0            # Q: Allan sigma = sqrt(3) Q / tau
    noise_density_deg_per_sqrt_h: 0.36  # N (angle random walk): sigma = N / sqrt(tau)
    bias_instability_deg_per_h: 7.5   # B (real 1/f noise): flat floor sigma = 0.664 B
    random_walk_deg_per_h_per_sqrt_h: 27  # K (rate random walk): sigma = K sqrt(tau / 3)
    rate_ramp_deg_per_h2: 34          # R: a ramp of slope +-R (sign drawn per axis): sigma = R tau / sqrt(2)
    turn_on_bias_deg_per_h: 0         # 1-sigma of the constant bias drawn at turn-on
    lsb_deg_per_s: 0                  # output resolution: rate rounded to this step (0 = off)
    scale_factor_ppm: 0               # 1-sigma of each axis's scale-factor error, drawn per sensor
    misalignment_deg: 0               # 1-sigma of each axis's two misalignment angles, drawn per sensor
    g_sensitivity_deg_per_s_per_g: 0  # 1-sigma of each axis's response to specific force along x, y, z
  accel:
    noise_density_ug_per_sqrt_hz: 100 # white noise
    random_walk_m_per_s3_per_sqrt_hz: 0.0001  # bias random walk
    turn_on_bias_mg: 0
    lsb_mg: 0

# sensors:                    # optional per-sensor overrides, sensor i = imu{i} on /imu{i}/data
#   - {}                      # imu0: the defaults
#   - rotation: [0.70710678, 0, 0, 0.70710678]   # imu1: turned 90 deg about z
#     rate_hz: 200
