//! Clinics and their API keys: an operator manages the platform (every clinic), a
//! clinic's admin its own clinic's keys (issue 20's tenancy).

use super::*;
use crate::store::{KeyRow, NewKey};

impl Service {
    pub async fn create_clinic(
        &self,
        caller: &Caller,
        req: CreateClinic,
    ) -> Result<Clinic, ApiError> {
        Self::require_operator(caller)?;
        check_name("name", &req.name)?;
        if self.store.clinic_by_name(&req.name).await?.is_some() {
            return Err(ApiError::Conflict(format!(
                "a clinic named `{}` exists",
                req.name
            )));
        }
        let row = self
            .store
            .create_clinic(&auth::new_id("cli"), &req.name)
            .await?;
        self.audit(
            caller,
            "clinic.create",
            &row.id,
            serde_json::json!({"name": row.name}),
        )
        .await;
        Ok(Clinic {
            id: row.id,
            name: row.name,
            created_at: row.created_at,
        })
    }

    /// Every clinic for an operator (a page of them); its own for a clinic's admin.
    pub async fn list_clinics(
        &self,
        caller: &Caller,
        page: &ListQuery,
    ) -> Result<Page<Clinic>, ApiError> {
        let size = page.page_size()?;
        let rows = match caller.role {
            Role::Operator => {
                if let Some(a) = &page.after {
                    self.store
                        .clinic(a)
                        .await?
                        .ok_or_else(|| ApiError::invalid("after", format!("no clinic `{a}`")))?;
                }
                self.store
                    .clinics_page(page.after.as_deref(), size + 1)
                    .await?
            }
            Role::Admin => self
                .store
                .clinic(&caller.clinic_id)
                .await?
                .into_iter()
                .filter(|_| page.after.is_none())
                .collect(),
            Role::Clinician | Role::Device => {
                return Err(ApiError::Forbidden("this needs an admin key".into()));
            }
        };
        Ok(Page::of(rows, size, |c| c.id.clone()).map(|c| Clinic {
            id: c.id,
            name: c.name,
            created_at: c.created_at,
        }))
    }

    pub async fn create_key(
        &self,
        caller: &Caller,
        clinic_id: &str,
        req: CreateKey,
    ) -> Result<ApiKey, ApiError> {
        Self::require_key_manager(caller, clinic_id)?;
        if req.role == Role::Operator {
            return Err(ApiError::invalid(
                "role",
                "an operator key is minted only by `fesarm admin create-key` on the server",
            ));
        }
        if self.store.clinic(clinic_id).await?.is_none() {
            return Err(not_found("clinic", clinic_id));
        }
        if req.label.len() > 200 {
            return Err(ApiError::invalid("label", "at most 200 characters"));
        }
        let expires_at = auth::key_expiry(req.expires_in_s)
            .map_err(|reason| ApiError::invalid("expires_in_s", reason))?;
        match (req.role, &req.session_id) {
            (Role::Device, None) => {
                return Err(ApiError::invalid(
                    "session_id",
                    "a device key needs its session",
                ));
            }
            (Role::Device, Some(s)) => {
                let session = self.store.session(clinic_id, s).await?.ok_or_else(|| {
                    ApiError::invalid(
                        "session_id",
                        format!("no session `{s}` in clinic `{clinic_id}`"),
                    )
                })?;
                if !session.status.is_open() {
                    return Err(ApiError::invalid(
                        "session_id",
                        format!("session `{s}` is closed"),
                    ));
                }
            }
            (_, Some(_)) => {
                return Err(ApiError::invalid(
                    "session_id",
                    "only a device key names a session",
                ));
            }
            _ => {}
        }
        let (key, hash) = auth::new_key().map_err(ApiError::Internal)?;
        let row = self
            .store
            .insert_key(NewKey {
                id: &auth::new_id("key"),
                clinic_id,
                role: req.role,
                key_sha256: &hash,
                session_id: req.session_id.as_deref(),
                label: &req.label,
                expires_at: expires_at.as_deref(),
            })
            .await?;
        self.audit(
            caller,
            "key.create",
            &row.id,
            serde_json::json!({
                "clinic_id": clinic_id,
                "role": row.role,
                "session_id": row.session_id,
                "expires_at": row.expires_at,
            }),
        )
        .await;
        Ok(ApiKey {
            key: Some(key),
            ..api_key(row)
        })
    }

    /// Revoke a key (an admin of its clinic, or the operator): it fails from the next
    /// request on, on REST and gRPC alike. Revoking a revoked key changes nothing.
    pub async fn revoke_key(&self, caller: &Caller, key_id: &str) -> Result<ApiKey, ApiError> {
        if !matches!(caller.role, Role::Operator | Role::Admin) {
            return Err(ApiError::Forbidden("this needs an admin key".into()));
        }
        let row = self
            .store
            .key_by_id(key_id)
            .await?
            .ok_or_else(|| not_found("key", key_id))?;
        // Another clinic's key is not found, as every other resource of it.
        Self::require_key_manager(caller, &row.clinic_id).map_err(|e| match e {
            ApiError::NotFound(_) => not_found("key", key_id),
            e => e,
        })?;
        let (row, revoked_now) = self
            .store
            .revoke_key(&row.id)
            .await?
            .ok_or_else(|| not_found("key", key_id))?;
        if revoked_now {
            self.audit(
                caller,
                "key.revoke",
                &row.id,
                serde_json::json!({"clinic_id": row.clinic_id, "role": row.role}),
            )
            .await;
        }
        Ok(api_key(row))
    }

    pub async fn list_keys(
        &self,
        caller: &Caller,
        clinic_id: &str,
        page: &ListQuery,
    ) -> Result<Page<ApiKey>, ApiError> {
        Self::require_key_manager(caller, clinic_id)?;
        let size = page.page_size()?;
        if self.store.clinic(clinic_id).await?.is_none() {
            return Err(not_found("clinic", clinic_id));
        }
        if let Some(a) = &page.after {
            self.store
                .key(clinic_id, a)
                .await?
                .ok_or_else(|| ApiError::invalid("after", format!("no key `{a}` in the clinic")))?;
        }
        let rows = self
            .store
            .keys(clinic_id, page.after.as_deref(), size + 1)
            .await?;
        Ok(Page::of(rows, size, |k| k.id.clone()).map(api_key))
    }
}

/// A stored key as the API shows it: never the key itself.
fn api_key(k: KeyRow) -> ApiKey {
    ApiKey {
        role: k.role,
        id: k.id,
        clinic_id: k.clinic_id,
        session_id: k.session_id,
        label: k.label,
        created_at: k.created_at,
        expires_at: k.expires_at,
        revoked_at: k.revoked_at,
        key: None,
    }
}
