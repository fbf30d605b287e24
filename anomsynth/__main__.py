from anomsynth.cli import main

raise SystemExit(main())
