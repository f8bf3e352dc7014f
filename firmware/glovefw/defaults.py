# Default glove configuration. This file is the single source of the pin map:
# hardware/wiring.md is generated from it (make wiring) and a test fails when
# they differ. At boot the firmware merges /config.json (saved with the
# CONFIG_SAVE command) over these values.
#
# GPIO numbers are ESP32-S3 GPIOs; "pad" is the XIAO silk-screen label.

DEFAULTS = {
    "version": 1,
    "loop_hz": 100,  # 100 default, up to 200
    "pins": {
        "i2c0_sda": {"gpio": 5, "pad": "D4"},
        "i2c0_scl": {"gpio": 6, "pad": "D5"},
        # Second controller, only for the split-bus option (needs a build with
        # UART0 free, e.g. SEEED_XIAO_ESP32S3; the generic S3 build mirrors the
        # REPL on GPIO43/44).
        "i2c1_sda": {"gpio": 43, "pad": "D6"},
        "i2c1_scl": {"gpio": 44, "pad": "D7"},
        "hall": {"gpio": 1, "pad": "D0/A0"},  # ADC1 channel 0
        "erm_thumb": {"gpio": 2, "pad": "D1"},
        "erm_index": {"gpio": 3, "pad": "D2"},
        "erm_middle": {"gpio": 4, "pad": "D3"},
        "erm_ring": {"gpio": 7, "pad": "D8"},
        "erm_little": {"gpio": 8, "pad": "D9"},
    },
    "i2c": {
        "freq_hz": 400000,
        "timeout_us": 5000,
    },
    # One entry per IMU: which bus (0 or 1) and 7-bit address. All JY61P ship
    # at 0x50; re-address each one before assembly (see hardware/README.md).
    "imus": [
        {"name": "hand", "bus": 0, "addr": 0x50},
        {"name": "thumb", "bus": 0, "addr": 0x51},
        {"name": "index", "bus": 0, "addr": 0x52},
        {"name": "middle", "bus": 0, "addr": 0x53},
        {"name": "ring", "bus": 0, "addr": 0x54},
        {"name": "little", "bus": 0, "addr": 0x55},
    ],
    "erm": {
        # L9110S: PWM on input A, input B tied low (forward only).
        "pwm_freq_hz": 1000,  # UNCONFIRMED best frequency for 8x2 mm ERMs
        "gain": [1.0, 1.0, 1.0, 1.0, 1.0],  # thumb, index, middle, ring, little
        "watchdog_ms": 200,  # all motors off when no HAPTICS command for this long
        # USB power budget: the five applied duties (1.0 = one motor at 100 %, after
        # the gain) may sum to at most this; above it all are scaled down together.
        # 3.5 x 80 mA (ERM current UNCONFIRMED, no datasheet) + 166 mA for the
        # ESP32, IMUs and Hall = 446 mA worst case, under USB 2.0's 500 mA.
        "max_total_duty": 3.5,
    },
    # Finger and thumb fusion (filters.py, fusion.py; equations in firmware/README.md).
    # Every time constant and window is in seconds (the same behaviour at 100 and 200 Hz).
    "fusion": {
        # complementary-filter time constant when the accelerometer is fully trusted:
        # its weight per step is dt / time_constant_s
        "time_constant_s": 0.7,
        # start-up (boot, config change): the time constant falls from
        # startup_time_constant_s to time_constant_s over startup_s, and no bias is learnt
        "startup_s": 1.0,
        "startup_time_constant_s": 0.1,
        # fingertip IMU position about its effective flexion axis (thumb, index, middle,
        # ring, little): distance along the finger and height above it (m). The lever-arm
        # acceleration (centripetal and tangential) is removed from the accelerometer
        # before its angle is taken (0 = no compensation). Defaults: least-squares fit on
        # the hand model (tests/bench/bench_glove.py prints it); measure on a real hand.
        "imu_distance_m": [0.045, 0.045, 0.050, 0.048, 0.039],
        "imu_height_m": [0.008, 0.017, 0.018, 0.018, 0.016],
        # adaptive weight: the accelerometer weight falls linearly to 0 as |a| (after the
        # compensation) leaves 1 g (tolerance low..high, in g) ...
        "acc_mag_tol_low_g": 0.1,
        "acc_mag_tol_high_g": 0.5,
        # ... as the relative flexion rate rises (deg/s) ...
        "rate_low_dps": 600.0,
        "rate_high_dps": 1200.0,
        # ... as the back of the hand turns faster (largest axis, deg/s) ...
        "hand_rate_low_dps": 60.0,
        "hand_rate_high_dps": 200.0,
        # ... and as the angular acceleration of the hand / of the finger's
        # flexion rises (deg/s^2: the compensation's residual grows with it).
        "hand_accel_low_dps2": 150.0,
        "hand_accel_high_dps2": 300.0,
        "rate_accel_low_dps2": 10000.0,
        "rate_accel_high_dps2": 30000.0,
        # The motion tests above never take the accelerometer weight below this
        # fraction of the full weight: over minutes the gyro bias drifts without
        # bound, while the motion's accelerometer error averages out (0 = pure gyro).
        "acc_weight_floor": 0.25,
        # ... and as gravity's projection on the flexion plane shrinks (g;
        # hand on its side: the accelerometer cannot see the bend).
        "proj_low_g": 0.25,
        "proj_high_g": 0.5,
        # accelerometer biases from the hinge constraint (gravity on the flexion plane is as
        # long in the fingertip as in the hand): learnt with this time constant (s; 0 = off)
        # while every test passes and the finger turns slower than acc_bias_rate_dps with an
        # angular acceleration below acc_bias_accel_dps2 (the compensation's residual)
        "acc_bias_time_constant_s": 2.0,
        "acc_bias_rate_dps": 30.0,
        "acc_bias_accel_dps2": 500.0,
        # online gyro-bias estimate (adaptive filter): the relative-rate bias
        # absorbs the accelerometer corrections with this time constant (s; 0 = off)
        "bias_time_constant_s": 5.0,
        # damping: relative rates within +-deadband are taken as 0 (deg/s)
        "gyro_deadband_dps": 0.5,
        # thumb rotation from gravity: trusted when the hand x component rotated into
        # the thumb frame exceeds rot_proj_high_g, not at all below rot_proj_low_g
        # (a flat hand: gravity is along the rotation axis, gyro only)
        "rot_proj_low_g": 0.2,
        "rot_proj_high_g": 0.4,
        # thumb-rotation anchors. Pinch: while the Hall sensor reads contact the
        # rotation is pulled to pinch_rot_deg (per user: CALIBRATE step 3 sets it from
        # the pinched capture) with time constant pinch_anchor_s (0 = off); the error
        # found at each new contact, over the time since the last one, corrects the
        # rotation-rate bias by pinch_bias_gain of it. Flat hand (off by default): a rest
        # calibration with every bend within flat_bend_deg sets the rotation to 0 (the ZERO
        # pose); wrong whenever the thumb rests turned out with a flat hand (measured: a
        # thumb held at 20 deg then read 14.8 deg RMS off), so only for users who never do.
        "pinch_rot_deg": 40.0,
        "pinch_anchor_s": 0.1,
        "pinch_bias_gain": 0.5,
        "flat_anchor": False,
        "flat_bend_deg": 10.0,
        # STATE thumb_rot_drift: grows by rot_drift_dps while nothing references the
        # rotation, shrinks with gravity, is pinch_rot_tol_deg after an anchor
        "rot_drift_dps": 0.5,
        "pinch_rot_tol_deg": 2.0,
        # rest calibration: when every IMU is still for rest_s (each raw gyro axis
        # within rest_gyro_span_dps, each acc axis within rest_acc_span_g), every gyro
        # bias is set to the window mean if no axis exceeds rest_bias_max_dps (0 s = off)
        "rest_s": 1.0,
        "rest_gyro_span_dps": 1.0,
        "rest_acc_span_g": 0.05,
        "rest_bias_max_dps": 10.0,
        # output moving average window (s; 0 = off). The paper's 6 samples at 100 Hz is
        # 0.06 s; a window of n samples lags by (n - 1) / 2 samples (25 ms for 6 at 100 Hz)
        "moving_average_s": 0.0,
        "thumb_rot_limit_deg": 90.0,  # thumb rotation estimate clamped to +-this
        "zero_s": 0.5,  # averaged by ZERO (flat hand, held still), at most 256 loops
        "imu_retry_loops": 50,  # a failed IMU is retried every this many loops
    },
    # 49E Hall pinch sensor (hall.py; pinch in filters.Pinch).
    "hall": {
        "h_low_uv": 1690000,  # below: no pinch (UNCONFIRMED default; calibrate per user)
        "h_high_uv": 1900000,  # at/beyond: full pinch, contact (UNCONFIRMED; calibrate)
        "lowpass_beta": 0.3,  # weight of a new transitional level per loop (0..1]
        "oversample": 4,  # ADC readings averaged per loop
        "min_uv": 150000,  # readings outside [min_uv, max_uv] set flag bit3 (sensor fault)
        "max_uv": 3150000,
        "cal_samples": 50,  # loops averaged by each CALIBRATE capture step
        "cal_low_frac": 0.2,  # h_low = open + cal_low_frac * (pinched - open)
        "cal_high_frac": 0.85,  # h_high = open + cal_high_frac * (pinched - open)
        "cal_min_span_uv": 20000,  # pinched - open must differ by at least this
    },
    "glove_id": "glovity-glove",  # reported in VERSION
}
