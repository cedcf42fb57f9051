//! Standalone sensor-reader process (`sensor-reader --run-dir DIR`); the launcher normally runs
//! the same code as `backdrive stage sensor-reader`.
#[global_allocator]
static ALLOC: backdrive_rt::alloc::RtAllocator = backdrive_rt::alloc::RtAllocator;

fn main() {
    backdrive_rt::child::main_of(backdrive_types::StageId::SensorReader, sensor_reader::run)
}
