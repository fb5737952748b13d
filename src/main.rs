use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = lightspeed::cli::Cli::parse();
    match lightspeed::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the outermost context, then its causes.
            let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("lightspeed: error: {}", msg.join(": "));
            if e.is::<lightspeed::train::Interrupted>() {
                ExitCode::from(130)
            } else if lightspeed::is_user_error(&e) {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}
