//! Write a graph lightspeed's OpenVINO runtime compiles for a model, so that
//! `python_check/openvino_layers.py` profiles what runs: `cargo run --release --example
//! ov_graph MODEL.onnx OUT.onnx [logits]`. Without `logits`, the whole graph: the file's weights
//! rebuilt with the decoder Concat split away and a pooled head in one Conv per scale
//! (`onnx::Layout::SplitSkipConcat`, what the runtime compiles for a model whose head it does
//! not run itself). With `logits`, a pooled kernel head's graph as the runtime compiles it,
//! ending at the head's logits (`onnx::Layout::SplitHeadLogits`; the head runs in lightspeed).
use prost::Message;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() == 3 || (a.len() == 4 && a[3] == "logits"),
        "usage: ov_graph MODEL.onnx OUT.onnx [logits]"
    );
    let m = lightspeed::runtime::load_model(std::path::Path::new(&a[1]), None)?;
    let layout = if a.len() == 4 {
        lightspeed::onnx::Layout::SplitHeadLogits
    } else {
        lightspeed::onnx::Layout::SplitSkipConcat
    };
    let g = lightspeed::onnx::build_with(&m.folded, &m.meta, layout)?;
    std::fs::write(&a[2], g.encode_to_vec())?;
    Ok(())
}
