//! `prrctl models ...`.
use std::io::Write;

use prr_proto::v1 as pb;
use prr_proto::v1::models_client::ModelsClient;

use crate::{ModelsCommand, Remote, json, status_error};

/// Runs a `models` command.
pub async fn run(remote: &Remote, as_json: bool, cmd: ModelsCommand, out: &mut dyn Write) -> anyhow::Result<i32> {
    // ls and show read what one replica serves; the others change what that replica serves.
    match &cmd {
        ModelsCommand::Ls | ModelsCommand::Show(_) => {}
        ModelsCommand::Load(_) => remote.require_one("prrctl models load")?,
        ModelsCommand::Unload(_) => remote.require_one("prrctl models unload")?,
        ModelsCommand::Reload { .. } => remote.require_one("prrctl models reload")?,
    }
    let mut client = ModelsClient::new(remote.connect().await?);
    match cmd {
        ModelsCommand::Ls => {
            let r = client.list_models(pb::ListModelsRequest {}).await.map_err(|s| status_error("ListModels", s))?;
            let models = r.into_inner().models;
            if as_json {
                let list = models
                    .iter()
                    .map(|m| json::message("prr.v1.ModelSummary", m))
                    .collect::<anyhow::Result<Vec<_>>>()?;
                writeln!(out, "{}", serde_json::to_string_pretty(&list)?)?;
                return Ok(0);
            }
            if models.is_empty() {
                writeln!(out, "no models are served")?;
                return Ok(0);
            }
            let rows: Vec<[String; 7]> = models
                .iter()
                .map(|m| {
                    [
                        m.name.clone(),
                        m.latest_version.to_string(),
                        join(&m.versions),
                        m.tasks.join(","),
                        m.observation_size.to_string(),
                        json::action_space_text(&m.action_space),
                        m.module_count.to_string(),
                    ]
                })
                .collect();
            table(out, &["NAME", "LATEST", "VERSIONS", "TASKS", "OBS", "ACTIONS", "MODULES"], &rows)?;
            Ok(0)
        }
        ModelsCommand::Show(nv) => {
            let m = client
                .get_model(pb::GetModelRequest { name: nv.name, version: nv.version })
                .await
                .map_err(|s| status_error("GetModel", s))?
                .into_inner();
            if as_json {
                writeln!(out, "{}", serde_json::to_string_pretty(&json::manifest(&m)?)?)?;
            } else {
                show(out, &m)?;
            }
            Ok(0)
        }
        ModelsCommand::Load(nv) => {
            let r = client.load_model(pb::LoadModelRequest { name: nv.name, version: nv.version }).await;
            let s = r.map_err(|s| status_error("LoadModel", s))?.into_inner();
            print_statuses(out, as_json, &[s])
        }
        ModelsCommand::Unload(nv) => {
            let r = client.unload_model(pb::UnloadModelRequest { name: nv.name, version: nv.version }).await;
            let s = r.map_err(|s| status_error("UnloadModel", s))?.into_inner();
            print_statuses(out, as_json, &[s])
        }
        ModelsCommand::Reload { name } => {
            let r = client.reload_model(pb::ReloadModelRequest { name: name.unwrap_or_default() }).await;
            let models = r.map_err(|s| status_error("ReloadModel", s))?.into_inner().models;
            print_statuses(out, as_json, &models)
        }
    }
}

fn join(v: &[u32]) -> String {
    v.iter().map(u32::to_string).collect::<Vec<_>>().join(",")
}

/// Prints registry changes; exit code 1 when any version failed to load.
fn print_statuses(out: &mut dyn Write, as_json: bool, statuses: &[pb::ModelStatus]) -> anyhow::Result<i32> {
    if as_json {
        let list =
            statuses.iter().map(|s| json::message("prr.v1.ModelStatus", s)).collect::<anyhow::Result<Vec<_>>>()?;
        writeln!(out, "{}", serde_json::to_string_pretty(&list)?)?;
    } else {
        for s in statuses {
            writeln!(
                out,
                "{}: latest {}, versions [{}], loaded now [{}]",
                s.name,
                s.latest_version,
                join(&s.versions),
                join(&s.loaded)
            )?;
            for f in &s.failures {
                writeln!(out, "  version {} failed to load: {}", f.version, f.reason)?;
            }
        }
    }
    Ok(if statuses.iter().any(|s| !s.failures.is_empty()) { 1 } else { 0 })
}

fn show(out: &mut dyn Write, m: &pb::GetModelResponse) -> anyhow::Result<()> {
    let latest = if m.latest { " (latest)" } else { "" };
    writeln!(out, "model {} version {}{latest}", m.name, m.version)?;
    writeln!(out, "  path          {}", m.path)?;
    writeln!(out, "  observation   {} numbers", m.observation_size)?;
    writeln!(out, "  action space  {}", json::action_space_text(&m.action_space))?;
    writeln!(out, "levels and modules (module order: {})", m.module_order.join(", "))?;
    for l in &m.levels {
        writeln!(out, "  level {}", l.level)?;
        for md in &l.modules {
            let hidden = md.hidden_sizes.iter().map(u32::to_string).collect::<Vec<_>>().join("x");
            writeln!(
                out,
                "    {:<8} mask [{}]  hidden {} {}  {} parameters",
                md.id,
                md.mask.join(", "),
                if hidden.is_empty() { "none".into() } else { hidden },
                md.activation,
                md.parameter_count
            )?;
        }
    }
    writeln!(out, "tasks (weights w, normalised w_hat, in module order)")?;
    for t in &m.tasks {
        writeln!(out, "  {:<10} w {:?}  w_hat {:?}", t.name, t.weights, t.normalised_weights)?;
        if !t.log_std.is_empty() {
            writeln!(out, "  {:<10} log_std {:?}", "", t.log_std)?;
        }
    }
    if let Some(p) = &m.provenance {
        writeln!(out, "provenance")?;
        let mut envs: Vec<_> = p.environments.iter().collect();
        envs.sort_by(|a, b| a.0.cmp(b.0));
        for (task, e) in envs {
            let mut params: Vec<_> = e.params.iter().map(|(k, v)| format!("{k}={v}")).collect();
            params.sort();
            writeln!(out, "  environment {task}: {} {}", e.id, params.join(" "))?;
        }
        let mut episodes: Vec<_> = p.episodes.iter().map(|(k, v)| format!("{k}={v}")).collect();
        episodes.sort();
        writeln!(out, "  episodes    {}", episodes.join(" "))?;
        writeln!(out, "  seeds       {:?}", p.seeds)?;
        writeln!(out, "  hyperparameters {}", json::value(&p.hyperparameters))?;
        writeln!(out, "  git revision {}", p.git_revision)?;
        writeln!(out, "  created     {} (unix seconds)", p.created_unix)?;
        if !p.notes.is_empty() {
            writeln!(out, "  notes       {}", p.notes)?;
        }
    }
    Ok(())
}

/// Writes an aligned table.
pub fn table<const N: usize>(out: &mut dyn Write, header: &[&str; N], rows: &[[String; N]]) -> std::io::Result<()> {
    let mut widths = header.map(str::len);
    for r in rows {
        for (w, c) in widths.iter_mut().zip(r) {
            *w = (*w).max(c.len());
        }
    }
    let line = |cells: Vec<&str>| {
        cells.iter().zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect::<Vec<_>>().join("  ").trim_end().to_string()
    };
    writeln!(out, "{}", line(header.to_vec()))?;
    for r in rows {
        writeln!(out, "{}", line(r.iter().map(String::as_str).collect()))?;
    }
    Ok(())
}
