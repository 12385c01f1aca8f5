// A build script, so that cargo applies the [build-dependencies] hakari lists.
fn main() {}
