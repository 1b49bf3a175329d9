//! The `neurochip` command line: one thin function per subcommand, over the library API.
//!
//! Exit codes are a contract: 0 ok, 1 the chip rejects the network (a result, not a
//! failure), 2 usage, configuration or IO error.

mod cli;

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        Err(e) => {
            // clap prints help/version to stdout with exit 0; real usage errors exit 2.
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    match cli::dispatch(args) {
        Ok(cli::Outcome::Ok) => ExitCode::from(0),
        Ok(cli::Outcome::Rejected) => ExitCode::from(1),
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(2)
        }
    }
}
