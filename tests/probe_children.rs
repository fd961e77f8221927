//! The probes' child processes inherit no file of this process (`probe::child_command`).
//!
//! libhdf5 opens files without close-on-exec and `flock`s them. A child spawned while another
//! thread has a results file open for writing would hold that file's lock for as long as it runs,
//! and the next open of the file for writing (the next checkpoint) would fail with "unable to lock
//! file". The streaming child of a label volume (`fabric::volume::stream`) runs as long as the
//! extraction reads it. One test in this binary: the library is used in-process here, and no
//! other test may spawn children meanwhile.

use std::path::PathBuf;

#[test]
fn a_streaming_child_does_not_keep_a_file_written_here_locked() {
    let dir = tempfile::tempdir().unwrap();
    // A volume large enough that its child blocks on the full pipe while this test does not read.
    let labels = dir.path().join("labels.h5");
    {
        let f = hdf5_metno::File::create(&labels).unwrap();
        let v: Vec<u16> = (0..64 * 128 * 128).map(|i: usize| ((i / (128 * 128) / 16) * 64 + (i / 128 % 128 / 16) * 8 + i % 128 / 16) as u16 + 1).collect();
        f.new_dataset::<u16>().shape((64, 128, 128)).create("labels").unwrap().write_raw(&v).unwrap();
    }
    grainforce::probe::enable(PathBuf::from(env!("CARGO_BIN_EXE_grainforce")));

    // A results file open for writing while the child starts.
    let results = dir.path().join("results.h5");
    let w = hdf5_metno::File::create(&results).unwrap();
    w.new_dataset::<f64>().shape(4).create("x").unwrap();
    let (opened, header) = grainforce::fabric::volume::stream::open(&labels, "/labels").expect("probing is enabled").unwrap();
    assert_eq!(header.0, [64, 128, 128]);
    drop(w);
    // The child is still running (it is blocked on the pipe); the file can be opened for
    // writing again.
    let again = hdf5_metno::File::append(&results);
    assert!(again.is_ok(), "reopening a file written here while a probe child runs: {:?}", again.err());
    drop(again);
    drop(opened);
}
