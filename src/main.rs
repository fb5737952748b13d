use std::process::ExitCode;

use clap::Parser;

mod cli;

fn main() -> ExitCode {
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        Err(e) => {
            return match cli::clap_error_line(&e) {
                // --help and --version (exit 0); the help for a missing command (exit 2)
                None => {
                    let _ = e.print();
                    ExitCode::from(e.exit_code().clamp(0, 255) as u8)
                }
                // bad flags are bad input: one line, exit 2
                Some(line) => {
                    eprintln!("lightspeed: error: {line}");
                    ExitCode::from(2)
                }
            };
        }
    };
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the outermost context, then its causes.
            // (a cause that its context already quotes is not repeated)
            let mut msg = String::new();
            // first lines only: some causes (candle's, with RUST_BACKTRACE set) carry a
            // backtrace after their message
            for c in e
                .chain()
                .map(|c| c.to_string().lines().next().unwrap_or_default().to_string())
            {
                if !msg.contains(&c) {
                    if !msg.is_empty() {
                        msg.push_str(": ");
                    }
                    msg.push_str(&c);
                }
            }
            eprintln!("lightspeed: error: {msg}");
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
