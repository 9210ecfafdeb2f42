fn main() {
    let p = std::env::args().nth(1).unwrap();
    let c = dit::Checkpoint::open(std::path::Path::new(&p)).unwrap();
    let mut n = c.names();
    n.sort();
    for x in n {
        println!("{x} {:?} {}", c.shape(x).unwrap(), c.dtype(x).unwrap());
    }
}
