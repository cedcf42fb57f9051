//! Standalone recorder process (`recorder --run-dir DIR`).
fn main() {
    backdrive_rt::child::main_of(backdrive_types::StageId::Recorder, recorder::run)
}
