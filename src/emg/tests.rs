//! End-to-end tests: synthetic EMG in, activation out.

use super::*;

const FS_HZ: f64 = 2000.0;

/// Two slow profiles between 0.1 and 0.8: a sinusoid (period 10 s) and a triangle ramp
/// (period 12 s).
fn profile(t_s: f64) -> [f64; 2] {
    let sine = 0.45 + 0.35 * (2.0 * std::f64::consts::PI * t_s / 10.0).sin();
    let phase = (t_s / 12.0).fract();
    let triangle = 0.1 + 0.7 * (1.0 - (2.0 * phase - 1.0).abs());
    [sine, triangle]
}

const MVC_RMS_MV: [f64; 2] = [0.4, 0.7];

fn pulses_at(frames: usize, stim_hz: f64, fs_hz: f64) -> Vec<usize> {
    let mut out = Vec::new();
    let mut t = 0.0;
    while (t * fs_hz).round() < frames as f64 {
        out.push((t * fs_hz).round() as usize);
        t += 1.0 / stim_hz;
    }
    out
}

/// How well an estimate follows the activation, per channel, after the settling time.
#[derive(Debug)]
struct Recovery {
    /// RMS error relative to the RMS activation.
    error: [f64; 2],
    /// Least-squares slope of estimate on activation (1 when unbiased).
    slope: [f64; 2],
}

/// Calibrates on a synthetic 8 s MVC (seed 1), then estimates 40 s of the two profiles
/// (seed 2), with pulses of level 0.6 on both channels at `stim_hz`.
fn recovery(config: &ProcessorConfig, stim_hz: Option<f64>, fs_hz: f64) -> Recovery {
    let channels = MVC_RMS_MV.len();
    let mut synth = EmgSynthesizer::new(SynthConfig::default(), fs_hz, &MVC_RMS_MV, 1).unwrap();
    let frames = (8.0 * fs_hz) as usize;
    let mut mvc_emg = vec![0.0; frames * channels];
    synth
        .synthesize(&vec![1.0; frames * channels], &[], &mut mvc_emg)
        .unwrap();
    let mvc = calibrate_mvc(config, fs_hz, channels, &mvc_emg, &[]).unwrap();

    let frames = (40.0 * fs_hz) as usize;
    let activation: Vec<f64> = (0..frames)
        .flat_map(|i| profile(i as f64 / fs_hz))
        .collect();
    let pulse_frames = stim_hz.map_or(Vec::new(), |hz| pulses_at(frames, hz, fs_hz));
    let mut synth = EmgSynthesizer::new(SynthConfig::default(), fs_hz, &MVC_RMS_MV, 2).unwrap();
    let stim: Vec<StimPulse> = pulse_frames
        .iter()
        .flat_map(|&frame| {
            (0..channels).map(move |channel| StimPulse {
                channel,
                frame,
                level: 0.6,
            })
        })
        .collect();
    let mut emg = vec![0.0; activation.len()];
    synth.synthesize(&activation, &stim, &mut emg).unwrap();

    let mut processor = EmgProcessor::new(config.clone(), fs_hz, &mvc).unwrap();
    let pulses: Vec<Pulse> = stim
        .iter()
        .map(|p| Pulse {
            channel: p.channel,
            frame: p.frame,
        })
        .collect();
    let mut estimate = vec![0.0; emg.len()];
    processor.process(&emg, &pulses, &mut estimate).unwrap();

    let settle = (config.settling_time_s() * fs_hz).ceil() as usize;
    let mut out = Recovery {
        error: [0.0; 2],
        slope: [0.0; 2],
    };
    for c in 0..channels {
        let n = (frames - settle) as f64;
        let (mut se, mut sa, mut saa, mut sea, mut err2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for i in settle..frames {
            let a = activation[i * channels + c];
            let e = estimate[i * channels + c];
            se += e;
            sa += a;
            saa += a * a;
            sea += e * a;
            err2 += (e - a).powi(2);
        }
        out.error[c] = (err2 / saa).sqrt();
        out.slope[c] = (sea / n - se / n * sa / n) / (saa / n - (sa / n).powi(2));
    }
    out
}

/// Blanking matched to the synthetic artefact (5 ms long, blanked for 8 ms) and a comb
/// whose template averages over a few pulses: 17 of the M-wave's 20 ms survive the blanking
/// and only the comb removes them.
fn stim_config() -> ProcessorConfig {
    ProcessorConfig {
        blanking_ms: 8.0,
        comb_template_weight: 0.25,
        ..ProcessorConfig::default()
    }
}

#[test]
fn emg_recovers_activation_without_stimulation() {
    let r = recovery(&ProcessorConfig::default(), None, FS_HZ);
    eprintln!("no stimulation: {r:?}");
    assert!(r.error.iter().all(|&e| e < 0.10), "{r:?}");
}

#[test]
fn emg_recovers_activation_with_30_hz_stimulation() {
    let r = recovery(&stim_config(), Some(30.0), FS_HZ);
    eprintln!("30 Hz stimulation: {r:?}");
    assert!(r.error.iter().all(|&e| e < 0.10), "{r:?}");
    // Frigo's plain comb (template weight 1) removes the M-wave as well, a little noisier.
    let plain = ProcessorConfig {
        comb_template_weight: 1.0,
        ..stim_config()
    };
    let r = recovery(&plain, Some(30.0), FS_HZ);
    eprintln!("30 Hz stimulation, plain comb: {r:?}");
    assert!(r.error.iter().all(|&e| e < 0.12), "{r:?}");
    // Without the comb the M-wave tail swamps the estimate.
    let none = ProcessorConfig {
        mwave_filter: MWaveFilter::None,
        ..stim_config()
    };
    let r = recovery(&none, Some(30.0), FS_HZ);
    eprintln!("30 Hz stimulation without the comb: {r:?}");
    assert!(r.error.iter().all(|&e| e > 0.5), "{r:?}");
}

#[test]
fn emg_recovers_activation_at_the_trigno_rate() {
    // 1925.926 Hz: the 30 Hz period is 64.2 samples, not a whole number.
    let r = recovery(&stim_config(), Some(30.0), 1925.926);
    eprintln!("30 Hz stimulation at 1925.926 Hz: {r:?}");
    assert!(r.error.iter().all(|&e| e < 0.10), "{r:?}");
}

#[test]
fn emg_default_blanking_at_30_hz_is_unbiased_but_noisier() {
    // 25 ms of blanking leaves 8 ms of every 33 ms: the estimate stays unbiased (blanked
    // samples neither feed zeros to the envelope nor cut the band-pass's low frequencies)
    // but averages a quarter of the signal, so its noise roughly doubles.
    let r = recovery(&ProcessorConfig::default(), Some(30.0), FS_HZ);
    eprintln!("30 Hz stimulation, default 25 ms blanking: {r:?}");
    assert!(r.slope.iter().all(|&s| (s - 1.0).abs() < 0.06), "{r:?}");
    assert!(r.error.iter().all(|&e| e < 0.20), "{r:?}");
    // Feeding the filters zeros while blanked loses the band's low frequencies in the
    // short unblanked stretches: the estimate is biased low.
    let zero = ProcessorConfig {
        blanking: Blanking::HoldZero,
        ..ProcessorConfig::default()
    };
    let r = recovery(&zero, Some(30.0), FS_HZ);
    eprintln!("30 Hz stimulation, filters fed zeros while blanked: {r:?}");
    assert!(r.slope.iter().all(|&s| s < 0.9), "{r:?}");
}

#[test]
fn emg_processing_is_deterministic_and_block_size_invariant() {
    let channels = 3;
    let frames = 6000;
    let mut synth = EmgSynthesizer::new(SynthConfig::default(), FS_HZ, &[0.5; 3], 5).unwrap();
    let activation = vec![0.5; frames * channels];
    let stim: Vec<StimPulse> = pulses_at(frames, 30.0, FS_HZ)
        .into_iter()
        .map(|frame| StimPulse {
            channel: 1,
            frame,
            level: 0.8,
        })
        .collect();
    let mut emg = vec![0.0; frames * channels];
    synth.synthesize(&activation, &stim, &mut emg).unwrap();
    let pulses: Vec<Pulse> = stim
        .iter()
        .map(|p| Pulse {
            channel: p.channel,
            frame: p.frame,
        })
        .collect();
    let mvc = MvcCalibration::new(vec![0.3; 3]).unwrap();
    let run_blocks_with = |config: ProcessorConfig, block: usize| {
        let mut processor = EmgProcessor::new(config, FS_HZ, &mvc).unwrap();
        let mut out = vec![0.0; emg.len()];
        for start in (0..frames).step_by(block) {
            let end = (start + block).min(frames);
            let block_pulses: Vec<Pulse> = pulses
                .iter()
                .filter(|p| (start..end).contains(&p.frame))
                .map(|p| Pulse {
                    frame: p.frame - start,
                    ..*p
                })
                .collect();
            processor
                .process(
                    &emg[start * channels..end * channels],
                    &block_pulses,
                    &mut out[start * channels..end * channels],
                )
                .unwrap();
        }
        out
    };
    let run_blocks = |block| run_blocks_with(ProcessorConfig::default(), block);
    let whole = run_blocks(frames);
    assert_eq!(whole, run_blocks(frames));
    assert_eq!(whole, run_blocks(101));
    for config in [
        ProcessorConfig {
            blanking: Blanking::HoldZero,
            ..ProcessorConfig::default()
        },
        ProcessorConfig {
            comb_template_weight: 0.3,
            ..ProcessorConfig::default()
        },
        ProcessorConfig {
            mwave_filter: MWaveFilter::HighPass {
                cutoff_hz: 60.0,
                order: 2,
            },
            ..ProcessorConfig::default()
        },
    ] {
        let reference = run_blocks_with(config.clone(), frames);
        assert_eq!(reference, run_blocks_with(config, 101));
        assert_ne!(reference, whole);
    }

    // Sample by sample, and after a reset.
    let mut processor = EmgProcessor::new(ProcessorConfig::default(), FS_HZ, &mvc).unwrap();
    let mut out = vec![0.0; emg.len()];
    for _ in 0..2 {
        processor.reset();
        for i in 0..frames {
            let pulsed: Vec<usize> = pulses
                .iter()
                .filter(|p| p.frame == i)
                .map(|p| p.channel)
                .collect();
            processor
                .process_frame(
                    &emg[i * channels..(i + 1) * channels],
                    &pulsed,
                    &mut out[i * channels..(i + 1) * channels],
                )
                .unwrap();
        }
        assert_eq!(whole, out);
    }
    assert!(whole.iter().all(|&v| v >= 0.0 && v.is_finite()));
}

#[test]
fn emg_processing_rejects_bad_input_and_keeps_its_state() {
    let mvc = MvcCalibration::new(vec![0.3, 0.3]).unwrap();
    let mut processor = EmgProcessor::new(ProcessorConfig::default(), FS_HZ, &mvc).unwrap();
    let mut out = vec![0.0; 6];
    let good = [0.1, -0.1, 0.2, -0.2, 0.05, 0.0];
    let mut fresh = processor.clone();
    let mut expected = vec![0.0; 6];
    fresh.process(&good, &[], &mut expected).unwrap();

    let nan = [0.1, -0.1, 0.2, f64::NAN, 0.05, 0.0];
    let err = processor.process(&nan, &[], &mut out).unwrap_err();
    assert!(matches!(
        err,
        EmgError::NonFiniteSample {
            field: "samples",
            channel: 1,
            index: 1,
            ..
        }
    ));
    assert_eq!(
        err.to_string(),
        "`samples` sample 1 of channel 1 is not finite (NaN)"
    );
    let inf = [0.1, -0.1, f64::INFINITY, 0.0, 0.05, 0.0];
    assert!(matches!(
        processor.process(&inf, &[], &mut out),
        Err(EmgError::NonFiniteSample {
            channel: 0,
            index: 1,
            ..
        })
    ));
    // Five samples are not whole two-channel frames.
    assert!(matches!(
        processor.process(&good[..5], &[], &mut out[..5]),
        Err(EmgError::ChannelCount {
            field: "samples",
            ..
        })
    ));
    assert!(matches!(
        processor.process(&good, &[], &mut out[..4]),
        Err(EmgError::ChannelCount { field: "out", .. })
    ));
    assert!(matches!(
        processor.process_frame(&[0.1, 0.2, 0.3], &[], &mut out[..3]),
        Err(EmgError::ChannelCount {
            field: "frame",
            found: 3,
            expected: 2,
            ..
        })
    ));
    assert!(matches!(
        processor.process_frame(&[0.1, f64::NAN], &[], &mut out[..2]),
        Err(EmgError::NonFiniteSample { channel: 1, .. })
    ));
    let bad_channel = [Pulse {
        channel: 2,
        frame: 0,
    }];
    assert!(matches!(
        processor.process(&good, &bad_channel, &mut out),
        Err(EmgError::Pulse { index: 0, .. })
    ));
    let unsorted = [
        Pulse {
            channel: 0,
            frame: 2,
        },
        Pulse {
            channel: 1,
            frame: 1,
        },
    ];
    assert!(matches!(
        processor.process(&good, &unsorted, &mut out),
        Err(EmgError::Pulse { index: 1, .. })
    ));
    let past_end = [Pulse {
        channel: 0,
        frame: 3,
    }];
    assert!(matches!(
        processor.process(&good, &past_end, &mut out),
        Err(EmgError::Pulse { index: 0, .. })
    ));
    // None of that touched the filter state.
    processor.process(&good, &[], &mut out).unwrap();
    assert_eq!(out, expected);
}

#[test]
fn emg_processor_rejects_bad_configuration() {
    let mvc = MvcCalibration::new(vec![0.3]).unwrap();
    for fs in [0.0, -2000.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            EmgProcessor::new(ProcessorConfig::default(), fs, &mvc),
            Err(EmgError::SampleRate { .. })
        ));
    }
    let bad = |config: ProcessorConfig| {
        EmgProcessor::new(config, FS_HZ, &mvc)
            .err()
            .and_then(|e| match e {
                EmgError::Config { field, .. } => Some(field),
                _ => None,
            })
    };
    let d = ProcessorConfig::default;
    assert_eq!(
        bad(ProcessorConfig {
            blanking_ms: -1.0,
            ..d()
        }),
        Some("blanking_ms")
    );
    assert_eq!(
        bad(ProcessorConfig {
            bandpass_high_hz: 1200.0,
            ..d()
        }),
        Some("bandpass_high_hz")
    );
    assert_eq!(
        bad(ProcessorConfig {
            bandpass_high_hz: 10.0,
            ..d()
        }),
        Some("bandpass_high_hz")
    );
    assert_eq!(
        bad(ProcessorConfig {
            bandpass_order: 3,
            ..d()
        }),
        Some("bandpass_order")
    );
    assert_eq!(
        bad(ProcessorConfig {
            envelope_cutoff_hz: 0.0,
            ..d()
        }),
        Some("envelope_cutoff_hz")
    );
    assert_eq!(
        bad(ProcessorConfig {
            mwave_filter: MWaveFilter::HighPass {
                cutoff_hz: f64::NAN,
                order: 2
            },
            ..d()
        }),
        Some("mwave_filter.cutoff_hz")
    );
    assert_eq!(
        bad(ProcessorConfig {
            comb_template_weight: 0.0,
            ..d()
        }),
        Some("comb_template_weight")
    );
    assert_eq!(
        bad(ProcessorConfig {
            comb_template_weight: f64::NAN,
            ..d()
        }),
        Some("comb_template_weight")
    );
    assert!(matches!(
        MvcCalibration::new(vec![0.3, 0.0]),
        Err(EmgError::Mvc { channel: 1, .. })
    ));
    assert!(matches!(
        EmgProcessor::uncalibrated(ProcessorConfig::default(), FS_HZ, 0),
        Err(EmgError::ChannelCount { .. })
    ));
    // A silent or too-short MVC recording.
    assert!(matches!(
        calibrate_mvc(&ProcessorConfig::default(), FS_HZ, 1, &[0.0; 100], &[]),
        Err(EmgError::RecordingTooShort { frames: 100, .. })
    ));
    assert!(matches!(
        calibrate_mvc(&ProcessorConfig::default(), FS_HZ, 1, &[0.0; 10_000], &[]),
        Err(EmgError::Mvc { channel: 0, .. })
    ));
}

#[test]
fn emg_config_round_trips_through_json() {
    let config = ProcessorConfig {
        mwave_filter: MWaveFilter::HighPass {
            cutoff_hz: 60.0,
            order: 2,
        },
        ..ProcessorConfig::default()
    };
    let json = serde_json::to_string(&config).unwrap();
    let back: ProcessorConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(config, back);
    let partial: ProcessorConfig = serde_json::from_str(r#"{"blanking_ms": 20}"#).unwrap();
    assert_eq!(partial.blanking_ms, 20.0);
    assert_eq!(partial.envelope_cutoff_hz, 4.0);
}
