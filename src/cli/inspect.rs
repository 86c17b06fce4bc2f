//! `videovla inspect PATH`: format, tensor count, parameter count and dtypes of a checkpoint.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::PathBuf;
use videovla::checkpoint::{inspect, Container, Format, Inspection};

#[derive(Args, Debug)]
pub struct InspectArgs {
    /// A .safetensors file, a diffusers/transformers directory (config.json + weights, sharded
    /// or not), a diffusers pipeline root, a SAT checkpoint directory, or a torch .pt zip pickle.
    pub path: PathBuf,
    /// Also list every tensor: name, shape, dtype.
    #[arg(long)]
    pub tensors: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

fn format_id(f: Format) -> &'static str {
    match f {
        Format::DiffusersCogVideoXTransformer => "diffusers-cogvideox-transformer",
        Format::VideoVla => "videovla",
        Format::DiffusersCogVideoXVae => "diffusers-cogvideox-vae",
        Format::T5Encoder => "t5-encoder",
        Format::SatVideoVla => "sat-videovla",
        Format::DiffusersPipeline => "diffusers-pipeline",
        Format::Unknown => "unknown",
    }
}

fn human(n: usize) -> String {
    let f = n as f64;
    match n {
        0..=999 => n.to_string(),
        1_000..=999_999 => format!("{:.2} K", f / 1e3),
        1_000_000..=999_999_999 => format!("{:.2} M", f / 1e6),
        _ => format!("{:.3} B", f / 1e9),
    }
}

fn to_json(i: &Inspection, tensors: bool) -> serde_json::Value {
    let mut v = serde_json::json!({
        "path": i.path.display().to_string(),
        "format": format_id(i.format),
        "format_description": i.format.to_string(),
        "container": i.container.to_string(),
        "files": i.files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        "num_tensors": i.num_tensors(),
        "num_params": i.num_params(),
        "num_buffer_elements": i.num_buffer_elements(),
        "dtypes": i.dtype_counts(),
    });
    if tensors {
        v["tensors"] = i
            .tensors
            .iter()
            .map(|t| serde_json::json!({"name": t.name, "shape": t.shape, "dtype": t.dtype}))
            .collect();
    }
    if !i.components.is_empty() {
        v["components"] = i
            .components
            .iter()
            .map(|(n, c)| (n.clone(), to_json(c, tensors)))
            .collect::<serde_json::Map<_, _>>()
            .into();
    }
    v
}

fn print_text(i: &Inspection, tensors: bool, indent: &str) {
    println!("{indent}path:       {}", i.path.display());
    println!("{indent}format:     {} [{}]", i.format, format_id(i.format));
    let files = match i.container {
        Container::ShardedSafetensors => format!(
            "{} shards",
            i.files
                .iter()
                .filter(|f| !f.to_string_lossy().ends_with(".json"))
                .count()
        ),
        _ => format!(
            "{} file{}",
            i.files.len(),
            if i.files.len() == 1 { "" } else { "s" }
        ),
    };
    println!("{indent}container:  {} ({files})", i.container);
    println!("{indent}tensors:    {}", i.num_tensors());
    println!(
        "{indent}parameters: {} ({})",
        i.num_params(),
        human(i.num_params())
    );
    if i.num_buffer_elements() > 0 {
        println!(
            "{indent}buffers:    {} elements (stored, not parameters)",
            i.num_buffer_elements()
        );
    }
    let dt: Vec<String> = i
        .dtype_counts()
        .iter()
        .map(|(k, v)| format!("{k} {v}"))
        .collect();
    println!("{indent}dtypes:     {}", dt.join(", "));
    if tensors {
        let w = i.tensors.iter().map(|t| t.name.len()).max().unwrap_or(0);
        for t in &i.tensors {
            println!(
                "{indent}  {:<w$}  {:<20}  {}",
                t.name,
                format!("{:?}", t.shape),
                t.dtype
            );
        }
    }
    for (name, c) in &i.components {
        println!("{indent}component {name}:");
        print_text(c, tensors, &format!("{indent}  "));
    }
}

pub fn run(_g: &GlobalOpts, a: InspectArgs) -> Result<()> {
    let i = inspect(&a.path).context("inspect")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&to_json(&i, a.tensors))?);
    } else {
        print_text(&i, a.tensors, "");
    }
    Ok(())
}
