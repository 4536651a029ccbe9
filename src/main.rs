fn main() {
    println!("jouleplan");
}
