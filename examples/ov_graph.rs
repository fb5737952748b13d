//! Write the graph lightspeed's OpenVINO runtime compiles for a model (the file's weights
//! rebuilt with the decoder Concat split away and a pooled head in one Conv per scale,
//! `onnx::Layout::SplitSkipConcat`), so that `python_check/openvino_layers.py` profiles what
//! runs: `cargo run --release --example ov_graph MODEL.onnx OUT.onnx`.
use prost::Message;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(a.len() == 3, "usage: ov_graph MODEL.onnx OUT.onnx");
    let m = lightspeed::runtime::load_model(std::path::Path::new(&a[1]), None)?;
    let g = lightspeed::onnx::build_with(
        &m.folded,
        &m.meta,
        lightspeed::onnx::Layout::SplitSkipConcat,
    )?;
    std::fs::write(&a[2], g.encode_to_vec())?;
    Ok(())
}
