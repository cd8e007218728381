from model.native import main

main()
