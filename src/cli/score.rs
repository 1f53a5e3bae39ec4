use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use rlcnn::input::NpyWindows;
use rlcnn::output::{OutputFormat, RowWriter};
use rlcnn::{Error, Localizer, ModelWeights};

use super::{BackendOptions, FormatArg, EXIT_REJECTED};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights file (safetensors).
    #[arg(long)]
    weights: PathBuf,
    /// Pre-segmented windows: NPY [N, 400, 6], f32 or f64.
    #[arg(long)]
    input: PathBuf,
    /// Output file; standard output when absent. Written to a temporary file
    /// and renamed when complete.
    #[arg(long)]
    output: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = FormatArg::Csv)]
    format: FormatArg,
    #[command(flatten)]
    backend: BackendOptions,
    /// Windows read and passed to the backend at a time.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    batch_size: u32,
    /// No summary on standard error.
    #[arg(short, long)]
    quiet: bool,
}

/// The output file under construction: rows go to `<name>.partial`, renamed on success.
struct PendingOutput {
    partial: PathBuf,
    target: PathBuf,
}

fn partial_path(target: &Path) -> PathBuf {
    let mut name = target.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    target.with_file_name(name)
}

pub fn run(args: Args) -> rlcnn::Result<ExitCode> {
    let weights = Arc::new(ModelWeights::load(&args.weights)?);
    let backend = args.backend.build(weights.clone())?;
    let localizer = Localizer::new(weights, backend);
    let mut input = NpyWindows::open(&args.input)?;
    let total = input.len();

    let (sink, pending): (Box<dyn Write>, Option<PendingOutput>) = match &args.output {
        Some(target) => {
            let partial = partial_path(target);
            let file = File::create(&partial).map_err(|e| Error::Io {
                path: partial.clone(),
                source: e,
            })?;
            (
                Box::new(BufWriter::new(file)),
                Some(PendingOutput {
                    partial,
                    target: target.clone(),
                }),
            )
        }
        None => (Box::new(BufWriter::new(std::io::stdout().lock())), None),
    };
    let out_name = args.output.clone().unwrap_or_else(|| "<stdout>".into());
    let io_err = |e| Error::Io {
        path: out_name.clone(),
        source: e,
    };
    let format = match args.format {
        FormatArg::Csv => OutputFormat::Csv,
        FormatArg::Jsonl => OutputFormat::Jsonl,
    };
    let mut writer = RowWriter::new(format, sink);
    writer.write_header().map_err(io_err)?;

    let started = Instant::now();
    let (mut index, mut rejected) = (0usize, 0usize);
    let result = (|| -> rlcnn::Result<()> {
        loop {
            let chunk = input.next_chunk(args.batch_size as usize)?;
            if chunk.is_empty() {
                break;
            }
            for scored in localizer.localize(chunk)? {
                rejected += scored.is_err() as usize;
                writer.write_row(index, &scored).map_err(io_err)?;
                index += 1;
            }
        }
        writer.into_inner().flush().map_err(io_err)
    })();
    if let Err(e) = result {
        if let Some(p) = &pending {
            let _ = std::fs::remove_file(&p.partial);
        }
        return Err(e);
    }
    if let Some(p) = pending {
        std::fs::rename(&p.partial, &p.target).map_err(|e| Error::Io {
            path: p.target.clone(),
            source: e,
        })?;
    }
    let secs = started.elapsed().as_secs_f64();
    if !args.quiet {
        eprintln!(
            "scored {} of {total} windows ({rejected} rejected) in {secs:.2} s, {:.1} windows/s, backend: {}",
            total - rejected,
            total as f64 / secs.max(1e-9),
            localizer.backend().describe()
        );
    }
    Ok(if rejected > 0 {
        ExitCode::from(EXIT_REJECTED)
    } else {
        ExitCode::SUCCESS
    })
}
