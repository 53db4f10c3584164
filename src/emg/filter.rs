//! Butterworth filters as cascades of second-order sections.
//!
//! The sections come from the `biquad` crate (the RBJ cookbook forms, which are bilinear
//! transforms pre-warped at the corner frequency). A digital Butterworth filter of even
//! order N is the cascade of N/2 such sections at the same corner, with the quality
//! factors Q_k = 1 / (2 cos θ_k), θ_k = π (2k + 1) / (2N), k = 0 … N/2 − 1, of the analogue
//! prototype's conjugate pole pairs.

use biquad::{Biquad, Coefficients, DirectForm2Transposed, Hertz, Type};

use super::EmgError;

/// Which side of the corner frequency a [`Butterworth`] passes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Pass {
    Low,
    High,
}

/// An even-order Butterworth low- or high-pass filter with persistent state.
#[derive(Debug, Clone)]
pub(crate) struct Butterworth {
    sections: Vec<DirectForm2Transposed<f64>>,
}

impl Butterworth {
    /// Designs the filter; `field` and `order_field` name the configuration options in
    /// errors.
    pub(crate) fn new(
        pass: Pass,
        fs_hz: f64,
        corner_hz: f64,
        order: usize,
        field: &'static str,
        order_field: &'static str,
    ) -> Result<Self, EmgError> {
        if order == 0 || order % 2 != 0 || order > 12 {
            return Err(EmgError::Config {
                field: order_field,
                value: order as f64,
                reason: "the Butterworth order must be even, between 2 and 12",
            });
        }
        if !(corner_hz.is_finite() && corner_hz > 0.0 && corner_hz < fs_hz / 2.0) {
            return Err(EmgError::Config {
                field,
                value: corner_hz,
                reason: "the corner frequency must be finite, > 0 and below fs_hz / 2",
            });
        }
        let bad_design = EmgError::Config {
            field,
            value: corner_hz,
            reason: "the filter design was rejected (corner outside (0, fs_hz / 2))",
        };
        let fs = Hertz::<f64>::from_hz(fs_hz).map_err(|_| bad_design.clone())?;
        let f0 = Hertz::<f64>::from_hz(corner_hz).map_err(|_| bad_design.clone())?;
        let kind = match pass {
            Pass::Low => Type::LowPass,
            Pass::High => Type::HighPass,
        };
        let mut sections = Vec::with_capacity(order / 2);
        for k in 0..order / 2 {
            let theta = std::f64::consts::PI * (2 * k + 1) as f64 / (2 * order) as f64;
            let q = 1.0 / (2.0 * theta.cos());
            let coefficients = Coefficients::<f64>::from_params(kind, fs, f0, q)
                .map_err(|_| bad_design.clone())?;
            sections.push(DirectForm2Transposed::<f64>::new(coefficients));
        }
        Ok(Self { sections })
    }

    /// Filters one sample.
    #[inline]
    pub(crate) fn run(&mut self, x: f64) -> f64 {
        let mut y = x;
        for section in &mut self.sections {
            y = section.run(y);
        }
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Steady-state gain at `f_hz`, measured on a long sine.
    fn gain(filter: &mut Butterworth, fs_hz: f64, f_hz: f64) -> f64 {
        let n = (fs_hz * 4.0) as usize;
        let mut peak: f64 = 0.0;
        for i in 0..n {
            let x = (2.0 * std::f64::consts::PI * f_hz * i as f64 / fs_hz).sin();
            let y = filter.run(x);
            if i > n / 2 {
                peak = peak.max(y.abs());
            }
        }
        peak
    }

    #[test]
    fn emg_butterworth_is_minus_3_db_at_the_corner() {
        for order in [2, 4] {
            let mut lp = Butterworth::new(Pass::Low, 2000.0, 100.0, order, "f", "o").unwrap();
            let g = gain(&mut lp, 2000.0, 100.0);
            assert!((g - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-3, "{g}");
            let mut hp = Butterworth::new(Pass::High, 2000.0, 100.0, order, "f", "o").unwrap();
            let g = gain(&mut hp, 2000.0, 100.0);
            assert!((g - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-3, "{g}");
        }
        let mut lp = Butterworth::new(Pass::Low, 2000.0, 100.0, 4, "f", "o").unwrap();
        assert!(gain(&mut lp, 2000.0, 10.0) > 0.999);
        let mut lp = Butterworth::new(Pass::Low, 2000.0, 100.0, 4, "f", "o").unwrap();
        assert!(gain(&mut lp, 2000.0, 400.0) < 0.01);
    }

    #[test]
    fn emg_butterworth_rejects_bad_designs() {
        assert!(Butterworth::new(Pass::Low, 2000.0, 1000.0, 2, "f", "o").is_err());
        assert!(Butterworth::new(Pass::Low, 2000.0, f64::NAN, 2, "f", "o").is_err());
        assert!(Butterworth::new(Pass::Low, 2000.0, 10.0, 3, "f", "o").is_err());
        assert!(Butterworth::new(Pass::Low, 2000.0, 10.0, 0, "f", "o").is_err());
    }
}
