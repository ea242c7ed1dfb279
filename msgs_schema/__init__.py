"""The topic contract of abf-ros (``msgs_schema.contract``) and the interface package the install builds."""
