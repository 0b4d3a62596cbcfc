# The bundled fixture bags/dynamic4 (regenerate with bags/make_bags.sh; do not edit without doing so).
# A 4-gyro array in motion (sum of sinusoids on each body axis, like the paper's dynamic test) with
# mixed mountings, two rates (100 and 125 Hz) and sampling phases, clock offsets, header-stamp
# jitter and a few dropped messages: the asynchronous case for alignment, mounting and
# time-offset estimation. Keys and units: see config/simulate_table1.yaml.
seed: 20222
sensor_count: 4
duration_s: 60
profile:
  type: dynamic
  components:                 # A sin(2 pi f t + phase) added on each body axis
    - {axis: x, amplitude_deg_per_s: 20, frequency_hz: 0.1, phase_deg: 0}
    - {axis: x, amplitude_deg_per_s: 5, frequency_hz: 1.0, phase_deg: 30}
    - {axis: y, amplitude_deg_per_s: 15, frequency_hz: 0.2, phase_deg: 60}
    - {axis: y, amplitude_deg_per_s: 3, frequency_hz: 2.0, phase_deg: 0}
    - {axis: z, amplitude_deg_per_s: 30, frequency_hz: 0.05, phase_deg: 90}
    - {axis: z, amplitude_deg_per_s: 8, frequency_hz: 0.5, phase_deg: 45}
defaults:
  jitter_s: 0.0002            # 0.2 ms std stamping error on every header stamp
  drop_probability: 0.002     # about 12-15 lost messages per sensor
  gyro:
    noise_density_deg_per_sqrt_h: 0.36
    bias_instability_deg_per_h: 7.5
    random_walk_deg_per_h_per_sqrt_h: 27
    rate_ramp_deg_per_h2: 34
    turn_on_bias_deg_per_s: 0.05
    lsb_rad_per_s: 6.103515625e-05    # 2^-14 rad/s
  accel:
    noise_density_ug_per_sqrt_hz: 100
    random_walk_m_per_s3_per_sqrt_hz: 0.0001
    turn_on_bias_mg: 2
    lsb_m_per_s2: 0.00048828125       # 2^-11 m/s^2
sensors:
  - rate_hz: 100              # imu0: the body frame
    rotation: [1, 0, 0, 0]
  - rate_hz: 100              # imu1: 90 deg about z, clock 5 ms behind, sampling 4 ms later
    rotation: [0.7071067811865476, 0, 0, 0.7071067811865476]
    time_offset_s: 0.005
    phase_s: 0.004
  - rate_hz: 125              # imu2: 180 deg about x, clock 2.5 ms ahead
    rotation: [0, 1, 0, 0]
    time_offset_s: -0.0025
    phase_s: 0.0015
  - rate_hz: 125              # imu3: 40 deg about (1, 2, 3)/sqrt(14), clock 7.5 ms behind
    rotation: [0.9396926207859084, 0.0914087284685044, 0.1828174569370088, 0.2742261854055132]
    time_offset_s: 0.0075
    phase_s: 0.006
