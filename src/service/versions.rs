//! Model versions: immutable, with their lineage; read, list (pages), compare.

use super::jobs::version_dto;
use super::types::*;
use super::{ApiError, Service, not_found};
use std::collections::HashMap;

impl Service {
    pub async fn list_versions(
        &self,
        caller: &super::auth::Caller,
        patient_id: &str,
        page: &ListQuery,
    ) -> Result<Page<ModelVersion>, ApiError> {
        Self::require_staff(caller)?;
        let size = page.page_size()?;
        self.patient_row(caller, patient_id).await?;
        if let Some(a) = &page.after {
            match self.store.version(&caller.clinic_id, a).await? {
                Some(v) if v.patient_id == patient_id => {}
                _ => {
                    return Err(ApiError::invalid(
                        "after",
                        format!("no model version `{a}` of patient `{patient_id}`"),
                    ));
                }
            }
        }
        let rows = self
            .store
            .versions_page(
                &caller.clinic_id,
                patient_id,
                page.after.as_deref(),
                size + 1,
            )
            .await?;
        Ok(Page::of(rows, size, |v| v.id.clone()).map(|v| version_dto(v, None)))
    }

    pub async fn get_version(
        &self,
        caller: &super::auth::Caller,
        id: &str,
        include_ident: bool,
    ) -> Result<ModelVersion, ApiError> {
        let v = self
            .store
            .version(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("model version", id))?;
        if caller.role == super::auth::Role::Device {
            // A device may read the version its own session uses.
            let ok = match &caller.session_id {
                Some(s) => self.handle(s)?.and_then(|h| h.model_version()).as_deref() == Some(id),
                None => false,
            };
            if !ok {
                return Err(not_found("model version", id));
            }
        }
        let ident = if include_ident {
            let json = self.store.version_ident_json(id).await?.unwrap_or_default();
            Some(serde_json::from_str(&json).map_err(|e| super::corrupt("ident_json", e))?)
        } else {
            None
        };
        Ok(version_dto(v, ident))
    }

    pub async fn compare_versions(
        &self,
        caller: &super::auth::Caller,
        a: &str,
        b: &str,
    ) -> Result<ModelComparison, ApiError> {
        Self::require_staff(caller)?;
        let va = self
            .store
            .version(&caller.clinic_id, a)
            .await?
            .ok_or_else(|| not_found("model version", a))?;
        let vb = self
            .store
            .version(&caller.clinic_id, b)
            .await?
            .ok_or_else(|| not_found("model version", b))?;
        if va.patient_id != vb.patient_id {
            return Err(ApiError::invalid(
                "b",
                "the two versions belong to different patients",
            ));
        }
        let all = self
            .store
            .versions_of(&caller.clinic_id, &va.patient_id)
            .await?;
        let parent: HashMap<&str, Option<&str>> = all
            .iter()
            .map(|v| (v.id.as_str(), v.parent_version_id.as_deref()))
            .collect();
        let descends = |from: &str, to: &str| {
            let mut cur = Some(from);
            while let Some(c) = cur {
                if c == to {
                    return true;
                }
                cur = parent.get(c).copied().flatten();
            }
            false
        };
        let related = descends(b, a) || descends(a, b);
        let ia = self.load_ident(a).await?;
        let ib = self.load_ident(b).await?;
        let (held_out, diffs) = tokio::task::spawn_blocking(move || -> Result<_, String> {
            let (pa, ma) = ia.torque_models().map_err(|e| e.to_string())?;
            let (pb, mb) = ib.torque_models().map_err(|e| e.to_string())?;
            let configs: Vec<[f64; 5]> = ia.data.training.iter().filter(|s| s.flag.is_none()).map(|s| s.config_rad).collect();
            let rms = |x: &crate::ident::gp::TorqueModel, y: &crate::ident::gp::TorqueModel| {
                let mut s = 0.0;
                for c in &configs {
                    let (p, q) = (x.predict_mean(c), y.predict_mean(c));
                    s += (0..4).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
                }
                (s / (configs.len().max(1) * 4) as f64).sqrt()
            };
            let mut diffs = serde_json::Map::new();
            diffs.insert("passive".into(), rms(&pa, &pb).into());
            for ((g, x), y) in ia.groups.iter().zip(&ma).zip(&mb) {
                diffs.insert(g.name.clone(), rms(x, y).into());
            }
            let mut held = serde_json::Map::new();
            for (k, v) in &ia.validation {
                held.insert(k.clone(), serde_json::json!({"a": v.semiparametric, "b": ib.validation.get(k).map(|w| w.semiparametric)}));
            }
            Ok((serde_json::Value::Object(held), serde_json::Value::Object(diffs)))
        })
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(ApiError::Internal)?;
        Ok(ModelComparison {
            a: a.into(),
            b: b.into(),
            related,
            held_out_error: held_out,
            prediction_rms_diff_nm: diffs,
        })
    }
}
