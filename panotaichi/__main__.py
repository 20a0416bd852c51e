from panotaichi.cli import main

raise SystemExit(main())
