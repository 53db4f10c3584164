//! File input and output for the CLI: models, state files, atomic writes.

use crate::model::{Model, ModelError, das3, default_arm};
use crate::sim::Plant;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error(transparent)]
    Ident(#[from] crate::ident::identify::IdentError),
    #[error(transparent)]
    Control(#[from] crate::control::ControlError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{0}")]
    Usage(String),
}

pub fn read(path: &Path) -> Result<Vec<u8>, CliError> {
    std::fs::read(path).map_err(|source| CliError::Io {
        path: path.display().to_string(),
        source,
    })
}

pub fn read_text(path: &Path) -> Result<String, CliError> {
    std::fs::read_to_string(path).map_err(|source| CliError::Io {
        path: path.display().to_string(),
        source,
    })
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> CliError + '_ {
    move |source| CliError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The temporary file beside `path` that [`write_atomic`] renames into place.
fn temporary_beside(path: &Path) -> std::path::PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Write `bytes` to a temporary file beside `path`, then rename it into place, so that a
/// failed run never leaves a half-written output.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CliError> {
    let io = io_error(path);
    let tmp = temporary_beside(path);
    std::fs::write(&tmp, bytes).map_err(&io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}

/// Fail now if [`write_atomic`] could not write `path` later: a mistyped `--out` should
/// cost nothing, not a whole protocol run. Creates and removes the temporary file.
pub fn check_writable(path: &Path) -> Result<(), CliError> {
    let io = io_error(path);
    if path.is_dir() {
        return Err(io(std::io::Error::new(
            std::io::ErrorKind::IsADirectory,
            "is a directory",
        )));
    }
    let tmp = temporary_beside(path);
    std::fs::write(&tmp, b"").map_err(&io)?;
    std::fs::remove_file(&tmp).map_err(io)
}

fn is_mat(bytes: &[u8]) -> bool {
    bytes.starts_with(b"MATLAB 5.0 MAT-file")
}

/// `default`, a model `.json`, or a DAS3 `model_struct.mat`. For a `.mat` model, an
/// `equilibrium.mat` beside it (DAS3 ships one) provides the equilibrium search's guess.
pub fn load_model(spec: &str) -> Result<Model, CliError> {
    if spec == "default" {
        return Ok(default_arm::default_model());
    }
    let path = Path::new(spec);
    if !path.exists() {
        return Err(ModelError::UnknownModel(spec.to_string()).into());
    }
    let bytes = read(path)?;
    if is_mat(&bytes) {
        let mut model = das3::import_das3_mat(&bytes)?;
        let eq = path.with_file_name("equilibrium.mat");
        if model.neutral_q_rad.is_none() && eq.is_file() {
            if let Ok(x) = mat_state(&read(&eq)?) {
                if x.len() >= model.dofs.len() {
                    model.neutral_q_rad = Some(x[..model.dofs.len()].to_vec());
                }
            }
        }
        return Ok(model);
    }
    let text = String::from_utf8(bytes)
        .map_err(|_| ModelError::Json(format!("{spec} is neither UTF-8 JSON nor a MAT file")))?;
    Ok(Model::from_json(&text)?)
}

/// The first numeric vector variable of a MAT file (DAS3's `equilibrium.mat` holds `x`).
fn mat_state(bytes: &[u8]) -> Result<Vec<f64>, CliError> {
    let file = matrw::load_matfile_from_u8(bytes)
        .map_err(|e| CliError::Usage(format!("MAT file: {e:?}")))?;
    if file.contains("x") {
        if let Some(v) = file["x"].to_vec::<f64>() {
            return Ok(v);
        }
    }
    file.iter()
        .find_map(|(_, v)| v.to_vec::<f64>())
        .ok_or_else(|| CliError::Usage("the MAT file holds no numeric vector".into()))
}

/// A full state vector from `.mat` (variable `x`) or `.csv`: either DAS3's
/// `index,name,value` layout or plain numbers (one per line or comma-separated).
pub fn load_state(path: &Path, plant: &Plant) -> Result<Vec<f64>, CliError> {
    let bytes = read(path)?;
    let x = if is_mat(&bytes) {
        mat_state(&bytes)?
    } else {
        let text = String::from_utf8(bytes)
            .map_err(|_| CliError::Usage(format!("{}: not a text or MAT file", path.display())))?;
        parse_state_csv(&text).map_err(|e| CliError::Usage(format!("{}: {e}", path.display())))?
    };
    plant.check_state(&x, &format!("state file {}", path.display()))?;
    Ok(x)
}

fn parse_state_csv(text: &str) -> Result<Vec<f64>, String> {
    let mut lines = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .peekable();
    let header = lines.peek().map(|h| h.to_ascii_lowercase());
    if let Some(h) = header.filter(|h| h.split(',').any(|c| c.trim() == "value")) {
        let col = h.split(',').position(|c| c.trim() == "value").unwrap_or(0);
        lines.next();
        return lines
            .enumerate()
            .map(|(i, l)| {
                l.split(',')
                    .nth(col)
                    .and_then(|v| v.trim().parse::<f64>().ok())
                    .ok_or_else(|| format!("row {} has no numeric `value`", i + 1))
            })
            .collect();
    }
    let mut out = Vec::new();
    for (i, l) in lines.enumerate() {
        for v in l.split(',') {
            out.push(
                v.trim()
                    .parse::<f64>()
                    .map_err(|_| format!("line {}: `{}` is not a number", i + 1, v.trim()))?,
            );
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_csv_layouts() {
        assert_eq!(
            parse_state_csv("index,name,value\n0,q_a,1.5\n1,q_b,-2\n").unwrap(),
            vec![1.5, -2.0]
        );
        assert_eq!(parse_state_csv("1,2\n3\n").unwrap(), vec![1.0, 2.0, 3.0]);
        assert!(
            parse_state_csv("1,x\n")
                .unwrap_err()
                .contains("not a number")
        );
    }
}
