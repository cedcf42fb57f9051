//! Standalone actuator-writer process (`actuator-writer --run-dir DIR`).
#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

fn main() {
    backdrive_rt::child::main_of(backdrive_types::StageId::ActuatorWriter, actuator_writer::run)
}
