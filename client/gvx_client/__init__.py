"""GVX client side: pure-Python access to brick stores (``gvx_client.store``) and, later, the
render service client. No VTK is imported here."""
