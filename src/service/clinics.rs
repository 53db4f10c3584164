//! Clinics and their API keys: an operator manages the platform (every clinic), a
//! clinic's admin its own clinic's keys (issue 20's tenancy).

use super::*;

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
        match (req.role, &req.session_id) {
            (Role::Device, None) => {
                return Err(ApiError::invalid(
                    "session_id",
                    "a device key needs its session",
                ));
            }
            (Role::Device, Some(s)) => {
                self.store.session(clinic_id, s).await?.ok_or_else(|| {
                    ApiError::invalid(
                        "session_id",
                        format!("no session `{s}` in clinic `{clinic_id}`"),
                    )
                })?;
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
            .insert_key(
                &auth::new_id("key"),
                clinic_id,
                req.role,
                &hash,
                req.session_id.as_deref(),
                &req.label,
            )
            .await?;
        self.audit(
            caller,
            "key.create",
            &row.id,
            serde_json::json!({"clinic_id": clinic_id, "role": row.role}),
        )
        .await;
        Ok(ApiKey {
            id: row.id,
            clinic_id: row.clinic_id,
            role: req.role,
            session_id: row.session_id,
            label: row.label,
            created_at: row.created_at,
            key: Some(key),
        })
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
        Ok(Page::of(rows, size, |k| k.id.clone()).map(|k| ApiKey {
            role: k.role,
            id: k.id,
            clinic_id: k.clinic_id,
            session_id: k.session_id,
            label: k.label,
            created_at: k.created_at,
            key: None,
        }))
    }
}
