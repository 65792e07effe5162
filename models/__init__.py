"""procab's numerical core: arrays in, arrays out. No web, database or file-format code lives here."""
