fn main() {
    println!("lmsc-runtime: under construction");
}
