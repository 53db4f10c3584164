//! The EMG-influenced layer (thesis §6.3): assist as needed. On top of the quasi-static
//! controller's required excitation, each stimulated group gets only what the patient's
//! own voluntary excitation, estimated from EMG, lacks:
//!
//! u_fes,j = clamp(u_required,j − g · û_vol,j, 0, u_max,j).
//!
//! The voluntary share of an update, Σ min(g·û_vol,j, u_required,j) / Σ u_required,j, is
//! what the patient contributed; it rises as the patient recovers, and stimulation falls.

use super::statics::{ControlError, invalid};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AssistSettings {
    /// Weight g of the voluntary estimate: 1 credits it in full, 0 ignores it (plain FES).
    pub gain: f64,
}

impl Default for AssistSettings {
    fn default() -> Self {
        AssistSettings { gain: 1.0 }
    }
}

impl AssistSettings {
    pub fn validate(&self) -> Result<(), ControlError> {
        if !(self.gain.is_finite() && (0.0..=2.0).contains(&self.gain)) {
            return Err(invalid("assist.gain", "must be in [0, 2]"));
        }
        Ok(())
    }
}

/// One assist-as-needed update: the stimulation to add, and the voluntary share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assist {
    pub u_fes: Vec<f64>,
    /// Σ min(g·û_vol, u_required) / Σ u_required, in [0, 1]; 0 when nothing is required.
    pub voluntary_share: f64,
}

/// u_fes = clamp(u_required − g·û_vol, 0, u_max) per group, with its voluntary share.
pub fn assist(
    settings: &AssistSettings,
    u_required: &[f64],
    u_voluntary: &[f64],
    u_max: &[f64],
) -> Result<Assist, ControlError> {
    let n = u_required.len();
    for (field, v) in [("u_voluntary", u_voluntary), ("u_max", u_max)] {
        if v.len() != n {
            return Err(invalid(
                field,
                format!("has {} values for {n} groups", v.len()),
            ));
        }
    }
    for (field, v) in [
        ("u_required", u_required),
        ("u_voluntary", u_voluntary),
        ("u_max", u_max),
    ] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(invalid(format!("{field}[{i}]"), "is not finite"));
        }
    }
    let g = settings.gain;
    let (mut own, mut required) = (0.0, 0.0);
    let u_fes = (0..n)
        .map(|j| {
            let need = u_required[j].max(0.0);
            let credit = (g * u_voluntary[j].max(0.0)).min(need);
            own += credit;
            required += need;
            (need - credit).clamp(0.0, u_max[j].max(0.0))
        })
        .collect();
    Ok(Assist {
        u_fes,
        voluntary_share: if required > 0.0 { own / required } else { 0.0 },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stimulation_is_what_the_voluntary_drive_lacks() {
        let s = AssistSettings::default();
        let a = assist(
            &s,
            &[0.6, 0.2, 0.0, 0.9],
            &[0.2, 0.5, 0.3, 0.0],
            &[1.0, 1.0, 1.0, 0.7],
        )
        .unwrap();
        let want = [0.4, 0.0, 0.0, 0.7];
        for (u, w) in a.u_fes.iter().zip(want) {
            assert!((u - w).abs() < 1e-12, "{:?}", a.u_fes);
        }
        assert!((a.voluntary_share - 0.4 / 1.7).abs() < 1e-12);
        // More voluntary drive, never more stimulation (monotone in û_vol and g).
        let more = assist(&s, &[0.6, 0.2, 0.0, 0.9], &[0.4, 0.5, 0.3, 0.5], &[1.0; 4]).unwrap();
        assert!(more.u_fes.iter().zip(&a.u_fes).all(|(m, l)| m <= l));
        assert!(more.voluntary_share > a.voluntary_share);
        let plain = assist(&AssistSettings { gain: 0.0 }, &[0.6], &[0.5], &[1.0]).unwrap();
        assert_eq!((plain.u_fes[0], plain.voluntary_share), (0.6, 0.0));
        let idle = assist(&s, &[0.0], &[0.5], &[1.0]).unwrap();
        assert_eq!((idle.u_fes[0], idle.voluntary_share), (0.0, 0.0));
    }

    #[test]
    fn bad_inputs_name_the_field() {
        let s = AssistSettings::default();
        let e = assist(&s, &[0.1, 0.2], &[0.1], &[1.0, 1.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("u_voluntary"), "{e}");
        let e = assist(&s, &[0.1], &[f64::NAN], &[1.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains("u_voluntary[0]"), "{e}");
        assert!(AssistSettings { gain: -1.0 }.validate().is_err());
    }
}
