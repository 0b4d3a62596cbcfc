format: virtual_gyro/simulation
version: 1
seed: 20221
config:
  sensor_count: 4
  duration_s: 600.0
  start_time_s: 1700000000.0
  gravity: 9.80665
  parameter_spread: 0.0
  seed: 20221
  truth_rate_hz: 10.0
  random_walk_correlation:
    x:
    - [1.0, 0.3, 0.3, 0.3]
    - [0.3, 1.0, 0.3, 0.3]
    - [0.3, 0.3, 1.0, 0.3]
    - [0.3, 0.3, 0.3, 1.0]
    y:
    - [1.0, 0.3, 0.3, 0.3]
    - [0.3, 1.0, 0.3, 0.3]
    - [0.3, 0.3, 1.0, 0.3]
    - [0.3, 0.3, 0.3, 1.0]
    z:
    - [1.0, 0.3, 0.3, 0.3]
    - [0.3, 1.0, 0.3, 0.3]
    - [0.3, 0.3, 1.0, 0.3]
    - [0.3, 0.3, 0.3, 1.0]
  profile:
    type: static
    rate: [0.0, 0.0, 0.0]
  sensors:
  - rate_hz: 50.0
    rotation: [1.0, 0.0, 0.0, 0.0]
    time_offset_s: 0.0
    phase_s: 0.0
    jitter_s: 0.0
    latency_s: 0.0
    drop_probability: 0.0
    gyro:
      quantization: [0.0, 0.0, 0.0]
      noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
      bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
      random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
      rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
      turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
      lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    accel:
      noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
      random_walk: [0.0001, 0.0001, 0.0001]
      turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
      lsb: [0.00048828125, 0.00048828125, 0.00048828125]
  - rate_hz: 50.0
    rotation: [1.0, 0.0, 0.0, 0.0]
    time_offset_s: 0.0
    phase_s: 0.0
    jitter_s: 0.0
    latency_s: 0.0
    drop_probability: 0.0
    gyro:
      quantization: [0.0, 0.0, 0.0]
      noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
      bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
      random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
      rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
      turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
      lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    accel:
      noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
      random_walk: [0.0001, 0.0001, 0.0001]
      turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
      lsb: [0.00048828125, 0.00048828125, 0.00048828125]
  - rate_hz: 50.0
    rotation: [1.0, 0.0, 0.0, 0.0]
    time_offset_s: 0.0
    phase_s: 0.0
    jitter_s: 0.0
    latency_s: 0.0
    drop_probability: 0.0
    gyro:
      quantization: [0.0, 0.0, 0.0]
      noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
      bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
      random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
      rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
      turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
      lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    accel:
      noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
      random_walk: [0.0001, 0.0001, 0.0001]
      turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
      lsb: [0.00048828125, 0.00048828125, 0.00048828125]
  - rate_hz: 50.0
    rotation: [1.0, 0.0, 0.0, 0.0]
    time_offset_s: 0.0
    phase_s: 0.0
    jitter_s: 0.0
    latency_s: 0.0
    drop_probability: 0.0
    gyro:
      quantization: [0.0, 0.0, 0.0]
      noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
      bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
      random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
      rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
      turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
      lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    accel:
      noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
      random_walk: [0.0001, 0.0001, 0.0001]
      turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
      lsb: [0.00048828125, 0.00048828125, 0.00048828125]
truth: {topic: /truth/imu, frame_id: base_link, rate_hz: 10.0, messages: 6000}
sensors:
- name: imu0
  topic: /imu0/data
  rate_hz: 50.0
  rotation: [1.0, 0.0, 0.0, 0.0]
  time_offset_s: 0.0
  phase_s: 0.0
  jitter_s: 0.0
  latency_s: 0.0
  drop_probability: 0.0
  gyro:
    quantization: [0.0, 0.0, 0.0]
    noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
    bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
    random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
    rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
    lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    rate_ramp_slope: [-4.5787958771456174e-08, -4.5787958771456174e-08, -4.5787958771456174e-08]
    turn_on_bias_value: [4.3921039356719484e-05, 0.0010856572445518237, 0.0017758258280482534]
  accel:
    noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
    random_walk: [0.0001, 0.0001, 0.0001]
    turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
    lsb: [0.00048828125, 0.00048828125, 0.00048828125]
    turn_on_bias_value: [-0.0012724524849532187, 0.01750410685441602, -0.006866576484255191]
  gyro_datasheet:
    quantization_arcsec: [0.0, 0.0, 0.0]
    noise_density_deg_per_sqrt_h: [0.36, 0.36, 0.36]
    bias_instability_deg_per_h: [7.5, 7.5, 7.5]
    random_walk_deg_per_h_per_sqrt_h: [27.0, 27.0, 27.0]
    rate_ramp_deg_per_h2: [34.0, 34.0, 34.0]
    turn_on_bias_deg_per_h: [180.0, 180.0, 180.0]
    lsb_deg_per_s: [0.0034970568550465285, 0.0034970568550465285, 0.0034970568550465285]
    rate_ramp_slope_deg_per_h2: [-34.0, -34.0, -34.0]
    turn_on_bias_value_deg_per_h: [9.059364673084838, 223.93288119823842, 366.29037035096246]
  accel_datasheet:
    noise_density_ug_per_sqrt_hz: [100.00000000000001, 100.00000000000001, 100.00000000000001]
    random_walk_m_per_s3_per_sqrt_hz: [0.0001, 0.0001, 0.0001]
    turn_on_bias_mg: [2.0, 2.0, 2.0]
    lsb_mg: [0.0497908307118129, 0.0497908307118129, 0.0497908307118129]
    turn_on_bias_value_mg: [-0.12975404291508505, 1.78492215531461, -0.7001959368648]
  samples: 30000
  dropped: 0
  messages: 30000
- name: imu1
  topic: /imu1/data
  rate_hz: 50.0
  rotation: [1.0, 0.0, 0.0, 0.0]
  time_offset_s: 0.0
  phase_s: 0.0
  jitter_s: 0.0
  latency_s: 0.0
  drop_probability: 0.0
  gyro:
    quantization: [0.0, 0.0, 0.0]
    noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
    bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
    random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
    rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
    lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    rate_ramp_slope: [-4.5787958771456174e-08, -4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias_value: [-0.002178100912097754, 0.0003548193931620303, -0.00043427519642042634]
  accel:
    noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
    random_walk: [0.0001, 0.0001, 0.0001]
    turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
    lsb: [0.00048828125, 0.00048828125, 0.00048828125]
    turn_on_bias_value: [0.01242931073326933, -0.005484386154935354, 0.0010702806545970012]
  gyro_datasheet:
    quantization_arcsec: [0.0, 0.0, 0.0]
    noise_density_deg_per_sqrt_h: [0.36, 0.36, 0.36]
    bias_instability_deg_per_h: [7.5, 7.5, 7.5]
    random_walk_deg_per_h_per_sqrt_h: [27.0, 27.0, 27.0]
    rate_ramp_deg_per_h2: [34.0, 34.0, 34.0]
    turn_on_bias_deg_per_h: [180.0, 180.0, 180.0]
    lsb_deg_per_s: [0.0034970568550465285, 0.0034970568550465285, 0.0034970568550465285]
    rate_ramp_slope_deg_per_h2: [-34.0, -34.0, 34.0]
    turn_on_bias_value_deg_per_h: [-449.2655626204671, 73.18675338327849, -89.57568924757895]
  accel_datasheet:
    noise_density_ug_per_sqrt_hz: [100.00000000000001, 100.00000000000001, 100.00000000000001]
    random_walk_m_per_s3_per_sqrt_hz: [0.0001, 0.0001, 0.0001]
    turn_on_bias_mg: [2.0, 2.0, 2.0]
    lsb_mg: [0.0497908307118129, 0.0497908307118129, 0.0497908307118129]
    turn_on_bias_value_mg: [1.2674369670855317, -0.5592517480419261, 0.10913825359291922]
  samples: 30000
  dropped: 0
  messages: 30000
- name: imu2
  topic: /imu2/data
  rate_hz: 50.0
  rotation: [1.0, 0.0, 0.0, 0.0]
  time_offset_s: 0.0
  phase_s: 0.0
  jitter_s: 0.0
  latency_s: 0.0
  drop_probability: 0.0
  gyro:
    quantization: [0.0, 0.0, 0.0]
    noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
    bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
    random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
    rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
    lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    rate_ramp_slope: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias_value: [4.377481452151302e-05, 0.0008709365847404119, -0.0001350068376582359]
  accel:
    noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
    random_walk: [0.0001, 0.0001, 0.0001]
    turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
    lsb: [0.00048828125, 0.00048828125, 0.00048828125]
    turn_on_bias_value: [-0.04273983247001471, 0.015033248123293307, -0.010375637954940209]
  gyro_datasheet:
    quantization_arcsec: [0.0, 0.0, 0.0]
    noise_density_deg_per_sqrt_h: [0.36, 0.36, 0.36]
    bias_instability_deg_per_h: [7.5, 7.5, 7.5]
    random_walk_deg_per_h_per_sqrt_h: [27.0, 27.0, 27.0]
    rate_ramp_deg_per_h2: [34.0, 34.0, 34.0]
    turn_on_bias_deg_per_h: [180.0, 180.0, 180.0]
    lsb_deg_per_s: [0.0034970568550465285, 0.0034970568550465285, 0.0034970568550465285]
    rate_ramp_slope_deg_per_h2: [34.0, 34.0, 34.0]
    turn_on_bias_value_deg_per_h: [9.029203635782464, 179.6435659049889, -27.84715921160922]
  accel_datasheet:
    noise_density_ug_per_sqrt_hz: [100.00000000000001, 100.00000000000001, 100.00000000000001]
    random_walk_m_per_s3_per_sqrt_hz: [0.0001, 0.0001, 0.0001]
    turn_on_bias_mg: [2.0, 2.0, 2.0]
    lsb_mg: [0.0497908307118129, 0.0497908307118129, 0.0497908307118129]
    turn_on_bias_value_mg: [-4.35825001096345, 1.5329646845042197, -1.0580206242641685]
  samples: 30000
  dropped: 0
  messages: 30000
- name: imu3
  topic: /imu3/data
  rate_hz: 50.0
  rotation: [1.0, 0.0, 0.0, 0.0]
  time_offset_s: 0.0
  phase_s: 0.0
  jitter_s: 0.0
  latency_s: 0.0
  drop_probability: 0.0
  gyro:
    quantization: [0.0, 0.0, 0.0]
    noise_density: [0.00010471975511965977, 0.00010471975511965977, 0.00010471975511965977]
    bias_instability: [3.63610260832152e-05, 3.63610260832152e-05, 3.63610260832152e-05]
    random_walk: [2.181661564992912e-06, 2.181661564992912e-06, 2.181661564992912e-06]
    rate_ramp: [4.5787958771456174e-08, 4.5787958771456174e-08, 4.5787958771456174e-08]
    turn_on_bias: [0.0008726646259971648, 0.0008726646259971648, 0.0008726646259971648]
    lsb: [6.103515625e-05, 6.103515625e-05, 6.103515625e-05]
    rate_ramp_slope: [-4.5787958771456174e-08, 4.5787958771456174e-08, -4.5787958771456174e-08]
    turn_on_bias_value: [4.8842328047230025e-06, -0.001082659451939123, 0.0007708655213669133]
  accel:
    noise_density: [0.0009806650000000001, 0.0009806650000000001, 0.0009806650000000001]
    random_walk: [0.0001, 0.0001, 0.0001]
    turn_on_bias: [0.0196133, 0.0196133, 0.0196133]
    lsb: [0.00048828125, 0.00048828125, 0.00048828125]
    turn_on_bias_value: [-0.02718525987591858, -0.004305393962767108, -0.011204833880601733]
  gyro_datasheet:
    quantization_arcsec: [0.0, 0.0, 0.0]
    noise_density_deg_per_sqrt_h: [0.36, 0.36, 0.36]
    bias_instability_deg_per_h: [7.5, 7.5, 7.5]
    random_walk_deg_per_h_per_sqrt_h: [27.0, 27.0, 27.0]
    rate_ramp_deg_per_h2: [34.0, 34.0, 34.0]
    turn_on_bias_deg_per_h: [180.0, 180.0, 180.0]
    lsb_deg_per_s: [0.0034970568550465285, 0.0034970568550465285, 0.0034970568550465285]
    rate_ramp_slope_deg_per_h2: [-34.0, 34.0, -34.0]
    turn_on_bias_value_deg_per_h: [1.0074453331319022, -223.31454208581073, 159.0024274073133]
  accel_datasheet:
    noise_density_ug_per_sqrt_hz: [100.00000000000001, 100.00000000000001, 100.00000000000001]
    random_walk_m_per_s3_per_sqrt_hz: [0.0001, 0.0001, 0.0001]
    turn_on_bias_mg: [2.0, 2.0, 2.0]
    lsb_mg: [0.0497908307118129, 0.0497908307118129, 0.0497908307118129]
    turn_on_bias_value_mg: [-2.772125024949252, -0.43902800270909104, -1.1425750771773984]
  samples: 30000
  dropped: 0
  messages: 30000
conventions: {rotation: 'quaternion [w, x, y, z], TF body -> sensor: omega_body = R(q) * y_sensor', sample_time: true sampling
    instant t_k = phase_s + k / rate_hz after start_time_s (body clock), header_stamp: 'start + t_k - time_offset_s + N(0,
    jitter_s^2): header stamp + time_offset_s = body time of the sample, up to jitter', log_time: start + t_k + latency_s
    (the bag log / receive time), rate_ramp_slope: signed ramp of each axis (rad/s^2); |slope| = rate_ramp, turn_on_bias_value: the
    constant bias drawn for this run; turn_on_bias is its 1-sigma, units: 'SI inside (rad, rad/s, rad/s/sqrt(Hz), rad/s^2/sqrt(Hz),
    rad/s^2, m/s^2); *_datasheet blocks repeat them in the unit named in each key'}
