//! Per-element strength scaling: a patient's weakness as a scale on Fmax (issue 5,
//! `physio`). The model description is left as it was, so an identification of the
//! patient's arm stays tied to the model it was made from (`Model::content_hash`).

use super::{Plant, SimError, input_error};

impl Plant {
    /// Multiply every element's Fmax by its factor in `scale` (one per element, > 0).
    /// The Hill curves are in units of Fmax, so active and nonlinear passive forces
    /// scale with it; the weak linear stiffness stays the same in N/m
    /// (`DAS3-PHYSICS.md` §5), as it models slack tissue rather than muscle.
    pub fn scale_strength(&mut self, scale: &[f64]) -> Result<(), SimError> {
        if scale.len() != self.muscles.len() {
            return Err(input_error(
                "strength",
                format!(
                    "needs one factor per element ({}), got {}",
                    self.muscles.len(),
                    scale.len()
                ),
            ));
        }
        if let Some((i, f)) = scale
            .iter()
            .enumerate()
            .find(|(_, f)| !(f.is_finite() && **f > 0.0))
        {
            return Err(input_error(
                format!("strength[{i}]"),
                format!("must be finite and positive, got {f}"),
            ));
        }
        for (m, &f) in self.muscles.iter_mut().zip(scale) {
            m.fmax_n *= f;
            m.k1_pee /= f;
            m.k1_see /= f;
        }
        Ok(())
    }

    /// Fmax of element `i` as compiled (N), after any strength scaling.
    pub fn fmax_n(&self, i: usize) -> Option<f64> {
        self.muscles.get(i).map(|m| m.fmax_n)
    }
}
