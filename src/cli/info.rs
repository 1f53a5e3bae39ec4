use std::path::PathBuf;
use std::process::ExitCode;

use rlcnn::core::layout::Layout;
use rlcnn::core::model::{Architecture, Model};
use rlcnn::ModelWeights;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A weights file to describe; without it, the RL-CNN architecture is shown.
    #[arg(long)]
    weights: Option<PathBuf>,
}

fn print_model(model: &Model) {
    println!(
        "model: {} ({} parameters)",
        model.architecture,
        model.parameter_count()
    );
    for stage in model.stages() {
        println!(
            "  stage `{}` ({} parameters), input {}×{}×{}",
            stage.name,
            stage.parameter_count(),
            stage.input.height,
            stage.input.width,
            stage.input.channels
        );
        let shapes = stage.shapes().expect("built-in models are consistent");
        for (layer, shape) in stage.layers.iter().zip(shapes) {
            println!(
                "    {:<44} → {:<10} {:>12}",
                layer.kind(),
                shape.to_string(),
                layer.parameter_count()
            );
        }
    }
}

/// The layout's groups, regions and points (positions in mm).
fn print_layout(layout: &Layout) {
    println!(
        "layout: {} ({} groups, {} regions: {}; {} points)",
        layout.name,
        layout.group_count(),
        layout.region_count(),
        super::init_weights::shape_text(&layout.shape()),
        layout.point_count()
    );
    for group in &layout.groups {
        println!("  group {} ({} regions)", group.name, group.regions.len());
        for region in &group.regions {
            let points: Vec<String> = region
                .points
                .iter()
                .map(|p| format!("{} ({:.1}, {:.1})", p.name, p.x_mm, p.y_mm))
                .collect();
            match points.is_empty() {
                true => println!("    region {}: no points", region.name),
                false => println!(
                    "    region {}: {} points, x/y mm: {}",
                    region.name,
                    points.len(),
                    points.join(", ")
                ),
            }
        }
    }
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    match &args.weights {
        Some(path) => {
            let weights = ModelWeights::load(path)?;
            println!(
                "weights: {} (stored as {})",
                path.display(),
                weights.stored_as.as_str()
            );
            print_model(&weights.model);
            print_layout(&weights.metadata.layout);
            println!("metadata:");
            for (k, v) in weights.metadata.to_map() {
                println!("  {k} = {v}");
            }
        }
        None => {
            print_model(&Model::new(Architecture::RlCnn));
            print_layout(&Layout::paper());
        }
    }
    println!(
        "cpu backend: {} kernels, {} threads by default",
        rlcnn::backend::cpu::kernels::Isa::detect(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let adapters = rlcnn::backend::gpu::list_adapters();
    println!("compute adapters ({}):", adapters.len());
    if adapters.is_empty() {
        println!("  none: `--backend cpu` only. For a software Vulkan adapter install mesa-vulkan-drivers (lavapipe).");
    }
    for (index, a) in adapters.into_iter().enumerate() {
        let subgroups = match a.subgroup_lanes {
            Some((8, 8)) => ", subgroups of 8 lanes (subgroup8 kernels)".to_string(),
            Some((lo, hi)) if lo == hi => format!(", subgroups of {lo} lanes"),
            Some((lo, hi)) => format!(", subgroups of {lo}-{hi} lanes"),
            None => String::new(),
        };
        let f16 = if a.shader_f16 { ", SHADER_F16" } else { "" };
        println!(
            "  [{index}] {}  backend {}, type {}, driver {} {}{subgroups}{f16}",
            a.name, a.backend, a.device_type, a.driver, a.driver_info
        );
    }
    Ok(ExitCode::SUCCESS)
}
