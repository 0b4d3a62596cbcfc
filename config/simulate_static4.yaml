# The bundled fixture bags/static4 (regenerate with bags/make_bags.sh; do not edit without doing so).
# A static 4-gyro array with the paper's Table 1 noise, 50 Hz for 10 min: long enough for the
# Allan fits of N, B and K (K dominates beyond about 6 min for these values), small enough to
# ship (~4 MB). Keys and units: see config/simulate_table1.yaml.
seed: 20221                   # fixed: the fixture is regenerated bit for bit
sensor_count: 4
duration_s: 600
truth_rate_hz: 10             # the truth is constant here; 10 Hz is plenty
random_walk_correlation: 0.3  # correlated drift drivers (paper eq. 13), all pairs, all axes
profile: static
defaults:
  rate_hz: 50
  gyro:
    noise_density_deg_per_sqrt_h: 0.36
    bias_instability_deg_per_h: 7.5
    random_walk_deg_per_h_per_sqrt_h: 27
    rate_ramp_deg_per_h2: 34
    turn_on_bias_deg_per_s: 0.05      # 1-sigma; the drawn values are in the sidecar
    lsb_rad_per_s: 6.103515625e-05    # 2^-14 rad/s (0.0035 deg/s, a 16-bit +-115 deg/s part);
                                      # adds lsb^2/12 of white variance: +0.03% on N at 50 Hz
  accel:
    noise_density_ug_per_sqrt_hz: 100
    random_walk_m_per_s3_per_sqrt_hz: 0.0001
    turn_on_bias_mg: 2
    lsb_m_per_s2: 0.00048828125       # 2^-11 m/s^2 (0.05 mg)
