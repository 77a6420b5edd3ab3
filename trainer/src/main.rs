fn main() {
    println!("trainer: under construction");
}
